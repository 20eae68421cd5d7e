"""Argument types and parsers that several commands share, the loaders of stored inputs (a
results folder, trace files) whose failures are bad input, and :func:`writing`, around a
command's writes of its outputs.

A parser raises ``ValueError`` with the text that follows the option's name in the error line
(``must end in .parquet (got 'x.csv')``); typer calls it while parsing. A parser of an output
path also refuses a name longer than the file system allows, before any work is done.
"""

from __future__ import annotations

import errno
import math
import os
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated, Any, Callable, Iterator, NamedTuple, Optional

import typer

from drifteval.cli._common import bad_input, fail, one_line


class KeyValue(NamedTuple):
    key: str
    value: str


def key_value(text: str) -> KeyValue:
    key, sep, value = (part.strip() for part in text.partition("="))
    if not (sep and key and value):
        raise ValueError(f"must be KEY=VALUE (got {text!r})")
    return KeyValue(key, value)


def as_dict(option: str, pairs: list[KeyValue] | None) -> dict[str, str]:
    """Repeated ``KEY=VALUE`` options as a dict; a key given twice is bad input."""
    out: dict[str, str] = {}
    for key, value in pairs or ():
        if key in out:
            fail(option, f"gives {key} twice")
        out[key] = value
    return out


def number_or_text(text: str) -> Any:
    try:
        return float(text)
    except ValueError:
        return text


def controller_options(ref: str, texts: dict[str, str]) -> dict[str, Any]:
    """``--option`` strings typed by controller ``ref``'s own declaration (undeclared ones of an
    open-ended factory as numbers where they read as one); bad input names ``--controller`` or
    ``--option``. They are checked again when the controller is built."""
    from drifteval.control.options import OptionError
    from drifteval.control.registry import ControllerError, resolve

    with bad_input("--controller", ControllerError):
        info = resolve(ref)
        declared = {o.name: o for o in info.options}
    with bad_input("--option", OptionError):
        values = {k: declared[k].parse(v) if k in declared else number_or_text(v)
                  for k, v in texts.items()}
        return info.check_options(values)


def ending_in(*suffixes: str) -> Callable[[str], Path]:
    """A parser of an output path that must end in one of ``suffixes``."""
    def parse(text: str) -> Path:
        if Path(text).suffix.lower() not in suffixes:
            raise ValueError(f"must end in {' or '.join(suffixes)} (got {text!r})")
        return names_fit(text)

    return parse


def figure_path(text: str) -> Path:
    from drifteval.plots.road import FIGURE_SUFFIXES

    return ending_in(*FIGURE_SUFFIXES)(text)


def trace_file(text: str) -> Path:
    if Path(text).suffix.lower() != ".parquet" or not Path(text).is_file():
        raise ValueError(f"is not a .parquet file (got {text!r})")
    return Path(text)


def folder(text: str) -> Path:
    if not Path(text).is_dir():
        raise ValueError(f"is not a directory (got {text!r})")
    return Path(text)


def not_a_file(text: str) -> Path:
    """A folder to write into: its names within the file system's limit, not a file."""
    path = names_fit(text)
    try:
        is_file = path.exists() and not path.is_dir()
    except OSError:  # e.g. a path longer than the OS allows: its first write says so
        is_file = False
    if is_file:
        raise ValueError(f"must be a folder (got the file {text!r})")
    return path


def names_fit(text: str) -> Path:
    """``text`` as a Path, unless one of its names is longer than the file system allows (the
    OS would refuse it only once the command had done its work)."""
    path = Path(text)
    limit = _name_max(path)
    for name in path.parts:
        if len(os.fsencode(name)) > limit:
            raise ValueError(f"cannot be written: {os.strerror(errno.ENAMETOOLONG)} (a name of "
                             f"{len(os.fsencode(name))} bytes, {limit} allowed, in {text!r})")
    return path


def _name_max(path: Path) -> int:
    """The longest file name (bytes) in the folder nearest to ``path`` that exists."""
    from drifteval._io import NAME_MAX

    for folder in path.absolute().parents:
        try:
            if folder.is_dir():
                return os.pathconf(folder, "PC_NAME_MAX")
        except (OSError, ValueError, AttributeError):  # a name too long, no pathconf (Windows)
            return NAME_MAX
    return NAME_MAX


@contextmanager
def writing(option: str, path: Path) -> Iterator[None]:
    """Around the writes of the output ``option`` names (a file, or a folder of files): the
    OS's refusal (a name too long, a folder that cannot be written, a file in the way of a
    folder, a full disk) is one line naming the path and the OS's reason, exit code 2. Errors
    about other files (the inputs) go on as they are."""
    from drifteval.campaign.store import StoreError

    try:
        yield
    except StoreError as err:  # an atomic write of the store's helpers: it names the path
        if str(path) not in str(err):
            raise
        fail(option, one_line(err))
    except OSError as err:
        refused = Path(os.fsdecode(err.filename)) if err.filename else None
        if refused is None and err.errno not in _WRITE_ERRNOS:
            raise
        if refused is not None and not _concerns(refused, path):
            raise
        if refused is None or _is_tmp(refused):
            refused = path
        reason = err.strerror or str(err)
        if isinstance(err, FileExistsError) and refused.exists() and not refused.is_dir():
            reason = f"{refused} is a file, not a folder"
            refused = path
        fail(option, f"cannot write {refused}: {reason}")


# errors of a write that need not name a file (the disk, the quota, the file system)
_WRITE_ERRNOS = tuple(getattr(errno, name) for name in ("ENOSPC", "EDQUOT", "EFBIG", "EROFS")
                      if hasattr(errno, name))


def _concerns(refused: Path, path: Path) -> bool:
    """Whether an error about ``refused`` is one of writing ``path``: the path itself, a file in
    it, a folder on the way to it, or a file of its own beside it (its temporary file, a
    report's ``<stem>_files`` folder of figures)."""
    refused, path = refused.absolute(), path.absolute()
    beside = refused.parent == path.parent and (
        refused.name.startswith(path.stem) or _is_tmp(refused))
    return refused == path or path in refused.parents or refused in path.parents or beside


def _is_tmp(path: Path) -> bool:
    return path.name.startswith(".") and path.name.endswith(".tmp")


class SRange(NamedTuple):
    start_m: float
    end_m: float


def s_range(text: str) -> SRange:
    """``S0:S1`` in metres of s, S0 < S1."""
    try:
        lo, hi = (float(x) for x in text.split(":"))
    except ValueError:
        raise ValueError(f"must be S_START:S_END in m, e.g. 415:520 (got {text!r})") from None
    if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
        raise ValueError(f"must have S_START < S_END (got {text!r})")
    return SRange(lo, hi)


class Instants(tuple):
    """Times in s."""


def instants(text: str) -> Instants:
    try:
        values = Instants(float(v) for v in text.split(",") if v.strip())
    except ValueError:
        values = Instants()
    if not values or not all(math.isfinite(v) for v in values):
        raise ValueError(f"must be comma-separated numbers in s (got {text!r})")
    return values


FolderArg = Annotated[Path, typer.Argument(
    metavar="FOLDER", parser=folder, help="A campaign results folder, e.g. results/paper-table1.")]
JsonOpt = Annotated[bool, typer.Option("--json", help="Print JSON instead of text.")]


def load_folder(path: Path, *, check_controllers: str | bool = "installed"):
    """The campaign of a results folder (the spec in its manifest); bad input otherwise.
    ``check_controllers``: ``"installed"`` checks the arms whose controllers are installed
    (import-path arms are imported when they run); ``False`` for commands that only read its
    rows (``status``, ``table``)."""
    from drifteval.campaign.errors import CampaignError
    from drifteval.campaign.folder import load_folder_campaign
    from drifteval.campaign.spec import SpecError
    from drifteval.campaign.store import StoreError

    with bad_input(None, CampaignError, SpecError, StoreError):  # messages name the folder
        return load_folder_campaign(path, check_controllers=check_controllers)


def read_store(path: Path, read: Callable[[], Any]) -> Any:
    """``read()``; a store that does not read (a damaged part, a vanished file) is bad input."""
    import duckdb
    import pyarrow as pa

    from drifteval.campaign.store import StoreError

    try:
        return read()
    except (OSError, pa.ArrowException, duckdb.Error, StoreError) as err:
        fail(None, f"{path} does not read ({one_line(err)[:200]})")


def read_runs(paths: list[Path]) -> dict[str, tuple[Any, Any]]:
    """label -> (trace, scenario) of each trace file (labels: :func:`plots.compare.run_labels`);
    bad input unless every file is a trace and all share the road and the ice."""
    from drifteval.plots.compare import run_labels
    from drifteval.sim.closed_loop import read_trace

    loaded = []
    for path in paths:
        try:
            loaded.append(read_trace(path))
        except Exception as err:  # noqa: BLE001 - any unreadable file is bad input here
            fail("TRACE", f"{str(path)!r} is not a drifteval trace ({one_line(err)})")
    for path, (_, sc) in zip(paths[1:], loaded[1:]):
        if (sc.friction, sc.road) != (loaded[0][1].friction, loaded[0][1].road):
            fail("TRACE", f"{str(path)!r} has other ice patches or another road than "
                          f"{str(paths[0])!r}; compare runs of the same scenario")
    labels = run_labels([t.attrs.get("controller") for t, _ in loaded], [p.stem for p in paths])
    return dict(zip(labels, loaded))


RoadPresetOpt = Annotated[Optional[str], typer.Option(
    "--road-preset", metavar="NAME", help="A named road: paper (the default, the paper's "
    "55 mph two-lane road) or mountain (a 40 mph mountain road, 3.35 m lanes).")]
RoadFileOpt = Annotated[Optional[Path], typer.Option(
    "--road", metavar="FILE.toml", help="A road described in a TOML file with a [road] table, "
    "as in a campaign spec (preset, knots, knots_file or segments; lane_width_m).")]


def road_or_fail(preset: str | None, path: Path | None):
    """The road of ``--road-preset`` or ``--road`` (None: the paper's); bad input otherwise."""
    import tomllib

    from drifteval.scenario.road import RoadError, road_from_table, road_preset

    if preset is not None and path is not None:
        fail("--road", "cannot be combined with --road-preset")
    try:
        if preset is not None:
            return road_preset(preset)
        if path is None:
            return None
        if not path.is_file():
            fail("--road", f"{path} is not a file (a TOML file with a [road] table)")
        try:
            data = tomllib.loads(path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as err:
            fail("--road", f"{path} does not read as TOML ({one_line(err)})")
        table = data.get("road")
        if not isinstance(table, dict):
            fail("--road", f"{path} has no [road] table")
        return road_from_table(table, base=path.parent)
    except RoadError as err:
        if preset is not None:
            fail("--road-preset", str(err).removeprefix("preset: "))
        fail("--road", f"{path}: [road].{err}")


BELIEF_HELP = ("A field of the car the controller is built with, as a model error "
               "(repeatable): FIELD=F a factor on the true value (--belief m=1.1), FIELD+=D or "
               "FIELD-=D added to it (--belief a+=0.05), FIELD:=V the value itself (--belief "
               "m:=1800). The plant, the metrics and the trace keep the true car; a believed a "
               "alone moves b with it (the wheelbase stays).")


def believed_scenario(scenario, texts: list[str] | None):
    """``scenario`` whose controller believes in the car ``--belief`` texts describe."""
    from drifteval.vehicle import belief as belief_model

    if not texts:
        return scenario
    changes: dict[str, tuple[str, float]] = {}
    with bad_input("--belief", belief_model.BeliefError):
        for text in texts:
            field, op, x = belief_model.parse_change(text)
            if field in changes:
                fail("--belief", f"{field} is given twice; give each field once")
            changes[field] = (op, x)
        return scenario.replace(belief=belief_model.believed_car(scenario.vehicle, changes))


def belief_columns(scenario) -> dict[str, float]:
    """``belief_<field>`` of each field the controller believes otherwise ({}: none)."""
    if scenario.belief is None:
        return {}
    true, believed = scenario.vehicle.to_dict(), scenario.belief.to_dict()
    return {f"belief_{k}": v for k, v in believed.items() if true.get(k) != v}
