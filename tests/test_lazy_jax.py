"""JAX is imported and configured where drifteval first computes with it: the commands that
simulate nothing never import it, and what does compute meets float64 and registered pytrees."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import pytest


def _python(code: str, *args: str) -> str:
    proc = subprocess.run([sys.executable, "-c", textwrap.dedent(code), *args],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return proc.stdout.strip().splitlines()[-1]


# Runs a drifteval command in this process, then prints whether JAX was imported.
_COMMAND = """
import sys
from drifteval.cli import main
sys.argv = ["drifteval", *sys.argv[1:]]
try:
    main()
except SystemExit as exc:
    assert exc.code in (0, None), exc.code
print("jax" in sys.modules)
"""


def test_importing_the_package_and_the_store_imports_no_jax():
    code = """
    import sys
    import drifteval, drifteval.cli, drifteval.campaign.store, drifteval.campaign.aggregate
    import drifteval.control.registry, drifteval.vehicle.params, drifteval.scenario.scenarios
    import drifteval.control.mpc.ocp  # precompiled functions are made at their first call
    print("jax" in sys.modules)
    """
    assert _python(code) == "False"


def test_the_first_use_configures_jax_and_registers_the_parameter_classes():
    code = """
    import json, sys
    from drifteval.vehicle.params import LC500
    from drifteval.vehicle import single_track
    before = "jax" in sys.modules
    x = single_track.steady_state(LC500, 20.0)
    import jax
    print(json.dumps([before, str(x.dtype), jax.config.jax_enable_x64,
                      len(jax.tree_util.tree_leaves(LC500)) > 10]))
    """
    assert json.loads(_python(code)) == [False, "float64", True, True]


def test_a_class_defined_after_jax_was_imported_is_registered_at_once():
    code = """
    import jax
    from drifteval.vehicle.params import LC500
    print(len(jax.tree_util.tree_leaves(LC500)) > 10 and jax.config.jax_enable_x64)
    """
    assert _python(code) == "True"


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    """A finished one-run campaign (ESC, S2, 150 m), run in a process of its own."""
    work = tmp_path_factory.mktemp("lazy")
    spec = work / "one.toml"
    spec.write_text('[campaign]\nname = "one"\nseed = 1\n[scenario]\nkind = "s2"\n'
                    'distance_m = 150\n[ice]\nsets = 1\n[grid]\ncontroller = ["esc"]\n'
                    'v_ref_mps = [20]\n')
    proc = subprocess.run([sys.executable, "-m", "drifteval.cli", "run", str(spec), "--results",
                           str(work), "--jobs", "1"], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return work / "one"


@pytest.mark.parametrize("args", [["--help"], ["status", "{f}"], ["table", "{f}"],
                                  ["query", "{f}", "SELECT count(*) AS n FROM runs"],
                                  ["check", "{f}"], ["controllers"]])
def test_commands_that_simulate_nothing_import_no_jax(folder, args):
    assert _python(_COMMAND, *[a.format(f=folder) for a in args]) == "False"
