"""A spec or a results folder that names a controller by import path is code, like a Makefile:
only a launch (``run``, ``resume``) imports it, and says so first; ``run --dry-run``,
``status``, ``table``, ``query``, ``plot campaign`` and ``report`` import nothing of it and print
a note instead. The plugin here writes a marker file when its package or module is imported and
another when its factory is called, so each command shows whether it ran the code."""

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from drifteval.campaign.expand import iter_run_keys, iter_runs
from drifteval.campaign.spec import CHECK_INSTALLED, SpecError, check_code, parse_campaign
from drifteval.control.registry import (CodeNotLoaded, ControllerError, error_text,
                                        make_controller, no_import_paths)
from drifteval.scenario.scenarios import make_scenario

PACKAGE_INIT = '''
from pathlib import Path
Path({markers!r}, "package").write_text("imported")
'''

MODULE = '''
from pathlib import Path

from drifteval.control.esc import make_esc
from drifteval.control.options import Option

Path({markers!r}, "module").write_text("imported")


def make(scenario, gain=0.1):
    """The ESC, built by plugin code that leaves a marker."""
    Path({markers!r}, "factory").write_text("called")
    return make_esc(scenario)


make.options = (Option("gain", "float", 0.1, low=0.0, doc="unused"),)
make.relative_cost = 5.0  # its runs first in a launch, after the ESC's in a dry run
'''

SPEC = """
[campaign]
name = "{name}"
seed = 3

[scenario]
kind = "s2"
distance_m = 40

[ice]
sets = 1
patches = []

[arms.mine]
controller = "{package}.ctrl:make"
options = {{ gain = {gain} }}

[grid]
controller = ["esc", "mine"]
v_ref_mps = [15]
"""

NOTE = "note: arm 'mine' names the import path '{package}.ctrl:make'; it is code and is imported only"
IMPORTING = "importing the controller code the spec names: {package}.ctrl (arm mine)"


class Plugin:
    """A plugin package in a temporary folder, its markers, and the commands to run."""

    def __init__(self, root: Path, package: str) -> None:
        self.root, self.package = root, package
        self.markers = root / "markers"
        self.markers.mkdir(parents=True)
        pkg = root / "plugins" / package
        pkg.mkdir(parents=True)
        (pkg / "__init__.py").write_text(PACKAGE_INIT.format(markers=str(self.markers)))
        (pkg / "ctrl.py").write_text(textwrap.dedent(MODULE.format(markers=str(self.markers))))
        self.env = {**os.environ, "PYTHONPATH": os.pathsep.join(
            [str(root / "plugins"), os.environ.get("PYTHONPATH", "")])}
        self.results = root / "results"

    def spec(self, name: str = "nocode", gain: float = 0.2, extra: str = "") -> Path:
        path = self.root / f"{name}.toml"
        path.write_text(SPEC.format(name=name, package=self.package, gain=gain) + extra)
        return path

    def marked(self) -> list[str]:
        return sorted(p.name for p in self.markers.iterdir())

    def clear(self) -> None:
        for p in self.markers.iterdir():
            p.unlink()

    def drifteval(self, *args) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-m", "drifteval.cli", *map(str, args)],
                              capture_output=True, text=True, timeout=600, env=self.env)

    def note(self) -> str:
        return NOTE.format(package=self.package)


def _notes(stderr: str) -> list[str]:
    return [line for line in stderr.splitlines() if line.startswith("note: ")]


@pytest.fixture(scope="module")
def launched(tmp_path_factory):
    """The plugin, and its campaign run once for real (the launch output kept)."""
    plugin = Plugin(tmp_path_factory.mktemp("noimport"), "nocode_pkg")
    proc = plugin.drifteval("run", plugin.spec(), "--results", plugin.results, "--jobs", "1")
    assert proc.returncode == 0, proc.stderr
    return plugin, proc, plugin.marked()


def test_a_launch_names_the_modules_it_imports_once_then_imports_them(launched):
    plugin, proc, marked = launched
    lines = [line for line in proc.stderr.splitlines() if line.startswith("importing ")]
    assert lines == [IMPORTING.format(package=plugin.package)], proc.stderr
    # printed before the launch's own lines, that is before anything runs
    assert proc.stderr.splitlines()[0] == lines[0]
    assert marked == ["factory", "module", "package"]
    assert not _notes(proc.stderr)


def test_a_resume_names_the_modules_it_imports_once(launched):
    plugin, _, _ = launched
    plugin.clear()
    proc = plugin.drifteval("resume", plugin.results / "nocode", "--jobs", "1")
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr.count("importing the controller code") == 1
    assert plugin.marked() == ["factory", "module", "package"]


def test_a_dry_run_imports_nothing_and_lists_the_launch_run_ids(launched):
    plugin, _, _ = launched
    plugin.clear()
    proc = plugin.drifteval("run", plugin.spec(), "--results", plugin.results, "--dry-run")
    assert proc.returncode == 0, proc.stderr
    assert plugin.marked() == []
    (note,) = _notes(proc.stderr)
    assert note.startswith(plugin.note()) and "relative_cost were 1" in note
    from drifteval.campaign.store import CampaignStore

    listed = {line.split()[0] for line in proc.stdout.splitlines()[1:-1]}
    stored = set(CampaignStore(plugin.results / "nocode").read_rows()["run_id"].to_pylist())
    assert listed == stored and len(listed) == 2
    assert all(" done " in line for line in proc.stdout.splitlines()[1:-1])


@pytest.mark.parametrize("command", [
    ["status"], ["table"], ["table", "--format", "csv"],
    ["query", None, "SELECT count(*) AS n FROM runs"],
    ["plot", "campaign", None, "--output", "{root}/figures", "--format", "png"],
    ["report", None, "--output", "{root}/report.html"],
])
def test_reading_a_folder_imports_none_of_its_code(launched, command):
    plugin, _, _ = launched
    folder = plugin.results / "nocode"
    # the cached expected runs gone, so status and table expand the spec again (which read the
    # factory's relative_cost before)
    (folder / "expected.parquet").unlink(missing_ok=True)
    plugin.clear()
    args = [folder if a is None else a.format(root=plugin.root) for a in command]
    if command[0] not in ("query", "plot", "report"):
        args.append(folder)
    proc = plugin.drifteval(*args)
    assert proc.returncode == 0, proc.stderr
    assert plugin.marked() == [], proc.stderr
    (note,) = _notes(proc.stderr)
    assert note.startswith(plugin.note()), note
    assert "Traceback" not in proc.stderr


def test_bad_options_of_an_import_path_are_refused_at_the_launch(launched):
    plugin, _, _ = launched
    spec = plugin.spec(name="nocode-bad", gain=-1)
    plugin.clear()
    dry = plugin.drifteval("run", spec, "--results", plugin.results, "--dry-run")
    assert dry.returncode == 0 and plugin.marked() == [], dry.stderr
    proc = plugin.drifteval("run", spec, "--results", plugin.results, "--jobs", "1")
    assert proc.returncode == 2, proc.stderr
    importing, error = proc.stderr.strip().splitlines()
    assert importing == IMPORTING.format(package=plugin.package)
    assert error.startswith(f"Error: {spec}: [arms.mine].options.gain: must be a number in [0, inf)")
    assert not (plugin.results / "nocode-bad").exists()  # refused before any run
    assert "module" in plugin.marked() and "factory" not in plugin.marked()


def test_a_dry_run_that_needs_the_code_says_so(launched):
    """A [sensitivity] design over an import-path arm's option: its run ids depend on the option's
    declared kind (integers are rounded), which only the code knows."""
    plugin, _, _ = launched
    screened = '\n[sensitivity]\ntrajectories = 2\nparameters = { "mine.gain" = [0.1, 0.3] }\n'
    spec = plugin.spec(name="nocode-screen", extra=screened)
    spec.write_text(spec.read_text().replace("sets = 1\n", ""))
    plugin.clear()
    proc = plugin.drifteval("run", spec, "--results", plugin.results, "--dry-run")
    assert proc.returncode == 2, proc.stderr
    note, error = proc.stderr.strip().splitlines()
    assert note.startswith(plugin.note())
    assert error.startswith("Error: [sensitivity] screens options of arm 'mine'")
    assert plugin.marked() == []


@pytest.mark.parametrize("how", ["simulate", "spec"])
def test_a_factory_that_calls_sys_exit_is_one_line(tmp_path, how):
    if how == "simulate":
        args = ["simulate", "--controller", "sys:exit"]
    else:
        spec = tmp_path / "exit.toml"
        spec.write_text(SPEC.format(name="exit", package="x", gain=0).replace(
            'controller = "x.ctrl:make"\noptions = { gain = 0 }', 'controller = "sys:exit"'))
        args = ["run", spec, "--results", tmp_path / "results"]
    proc = subprocess.run([sys.executable, "-m", "drifteval.cli", *map(str, args)],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 2, proc.stderr
    error = proc.stderr.strip().splitlines()[-1]
    assert error.startswith("Error: ") and "raised SystemExit: <Scenario object>" in error
    assert "Scenario(" not in proc.stderr and "Traceback" not in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == (1 if how == "simulate" else 2)


# -- in process ------------------------------------------------------------------------------


@pytest.fixture()
def module_plugin(tmp_path, monkeypatch):
    """The plugin under a package name of this test's own (no module cached before it)."""
    package = f"nocode_{tmp_path.name.replace('-', '_').lower()}"
    plugin = Plugin(tmp_path, package)
    monkeypatch.syspath_prepend(str(tmp_path / "plugins"))
    yield plugin
    for name in [m for m in sys.modules if m == package or m.startswith(package + ".")]:
        del sys.modules[name]


def test_run_keys_import_nothing_and_have_the_ids_of_the_run_specs(module_plugin):
    campaign = parse_campaign(module_plugin.spec().read_text(), "x.toml",
                              check_controllers=CHECK_INSTALLED)
    assert module_plugin.marked() == []
    keys = list(iter_run_keys(campaign))
    assert module_plugin.marked() == []
    specs = list(iter_runs(campaign))  # run specs are for running: ordered by relative_cost
    assert module_plugin.marked() == ["module", "package"]
    assert [k.arm for k in keys] == ["esc", "mine"] and [s.arm for s in specs] == ["mine", "esc"]
    assert {k.run_id for k in keys} == {s.run_id for s in specs}


def test_check_code_imports_and_checks_what_the_parse_left_out(module_plugin):
    text = module_plugin.spec(gain=-1).read_text()
    campaign = parse_campaign(text, "x.toml", check_controllers="installed")  # a folder's spec
    assert module_plugin.marked() == []
    with pytest.raises(SpecError, match=r"x.toml: \[arms.mine\].options.gain: must be a number"):
        check_code(campaign)
    assert module_plugin.marked() == ["module", "package"]
    with pytest.raises(SpecError, match=r"\[arms.mine\].options.gain"):  # the default: all
        parse_campaign(text, "x.toml")


def test_no_import_paths_refuses_the_code_and_leaves_the_rest(module_plugin):
    scen = make_scenario("s2", 15.0, patches=(), distance_m=40.0)
    with no_import_paths():
        with pytest.raises(CodeNotLoaded, match="is an import path"):
            make_controller(f"{module_plugin.package}.ctrl:make", scen)
        assert make_controller("esc", scen).name == "esc"
    assert module_plugin.marked() == []
    make_controller(f"{module_plugin.package}.ctrl:make", scen)
    assert module_plugin.marked() == ["factory", "module", "package"]


def test_a_plugin_exception_is_named_in_one_bounded_line():
    scen = make_scenario("s2")
    with pytest.raises(ControllerError) as err:
        make_controller("sys:exit", scen)
    assert str(err.value) == ("controller 'sys:exit': factory sys:exit raised SystemExit: "
                              "<Scenario object>")
    with pytest.raises(ControllerError, match="raised TypeError: the JSON object must be str"):
        make_controller("json:loads", scen)
    text = error_text(RuntimeError("a very\nlong message " * 100))
    assert text.startswith("RuntimeError: a very long message a very") and "\n" not in text
    assert len(text) == len("RuntimeError: ") + 200 and text.endswith("...")
    assert error_text(SystemExit(3)) == "SystemExit: 3" and error_text(SystemExit()) == "SystemExit"
