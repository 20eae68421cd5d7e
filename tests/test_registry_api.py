"""register(): how a plugin that is not an installed package becomes a controller name, and the
deprecated ``CONTROLLERS`` table it replaces."""

import pytest

from drifteval.control import registry
from drifteval.control.esc import make_esc
from drifteval.control.registry import ControllerError, register, resolve, unregister


def make_own_esc(scenario, **options):
    """The ESC baseline under another name."""
    return make_esc(scenario, **options)


@pytest.fixture
def clean_registry():
    """Whatever a test registers or writes into BUILTIN is gone after it."""
    before, builtins = registry.registered(), dict(registry.BUILTIN)
    yield
    for name in set(registry.registered()) - set(before) - set(registry.BUILTIN):
        unregister(name)
    registry.BUILTIN.clear()
    registry.BUILTIN.update(builtins)


def test_a_registered_path_resolves_as_a_plugin(clean_registry):
    info = register("own_esc", f"{__name__}:make_own_esc")
    assert (info.ref, info.target, info.source) == ("own_esc", f"{__name__}:make_own_esc",
                                                    "plugin")
    assert resolve("own_esc") == info
    assert not info.is_import_path  # registered code, not a spec's import path
    assert info.doc == "The ESC baseline under another name."
    assert "own_esc" in [i.ref for i in registry.available()]
    assert registry.registered()["own_esc"] == info.target
    assert resolve("esc").source == "built-in"


def test_a_registered_factory_is_named_by_its_path_and_builds(clean_registry):
    from drifteval.scenario.scenarios import make_scenario

    info = register("own_esc", make_own_esc)
    assert info.target == f"{__name__}:make_own_esc"
    ctrl = registry.make_controller("own_esc", make_scenario("s2"))
    assert callable(ctrl.init) and callable(ctrl.step)


def test_a_factory_the_workers_cannot_import_is_refused(clean_registry):
    with pytest.raises(ControllerError, match="not importable by that path"):
        register("nested", lambda scenario: make_esc(scenario))


@pytest.mark.parametrize("name", ["esc", "mpc"])
def test_a_built_in_name_is_refused(clean_registry, name):
    with pytest.raises(ControllerError, match=rf"cannot register controller '{name}': it is a "
                                              r"built-in \(drifteval\.control\..*choose another"):
        register(name, f"{__name__}:make_own_esc")
    assert resolve(name).source == "built-in"


def test_a_second_factory_under_a_registered_name_needs_replace(clean_registry):
    register("own_esc", f"{__name__}:make_own_esc")
    register("own_esc", f"{__name__}:make_own_esc")  # the same again: nothing changes
    with pytest.raises(ControllerError, match="is registered as .*replace=True"):
        register("own_esc", "drifteval.control.esc:make_esc")
    assert register("own_esc", "drifteval.control.esc:make_esc", replace=True).target == \
        "drifteval.control.esc:make_esc"
    unregister("own_esc")
    with pytest.raises(ControllerError, match="unknown controller 'own_esc'"):
        resolve("own_esc")


@pytest.mark.parametrize("name, factory, message", [
    ("has space", "m:f", "a name is letters"),
    ("ok", "not a path", "is not an import path"),
    ("ok", 3, "give a factory"),
])
def test_bad_registrations_say_what_is_wrong(clean_registry, name, factory, message):
    with pytest.raises(ControllerError, match=message):
        register(name, factory)


def test_a_worker_adopts_the_parents_table(clean_registry):
    register("own_esc", f"{__name__}:make_own_esc")
    table = registry.registered()
    unregister("own_esc")  # a worker started with none
    registry.adopt(table)
    assert resolve("own_esc").source == "plugin"
    assert resolve("esc").source == "built-in"


def test_controllers_is_deprecated_and_still_registers(clean_registry):
    with pytest.warns(DeprecationWarning, match=r"`drifteval\.control\.registry\.CONTROLLERS` is "
                      r"deprecated since drifteval 0\.1\.0 and will be removed in 0\.2\.0; use "
                      r"`drifteval\.control\.registry\.register`"):
        table = registry.CONTROLLERS
    assert "esc" in table and dict(table) == registry.registered()
    table["own_esc"] = f"{__name__}:make_own_esc"
    assert resolve("own_esc").source == "plugin"
    del table["own_esc"]
    with pytest.raises(ControllerError):
        resolve("own_esc")


def test_a_name_written_into_builtin_resolves_as_a_plugin(clean_registry):
    registry.BUILTIN["own_esc"] = f"{__name__}:make_own_esc"
    assert resolve("own_esc").source == "plugin"
    registry.BUILTIN["esc"] = f"{__name__}:make_own_esc"  # a built-in's name, another factory
    assert resolve("esc").source == "plugin"
