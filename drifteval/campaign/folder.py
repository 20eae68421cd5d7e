"""A campaign's results folder and its manifest: where a campaign's folder is, the campaign a
folder holds (read from its manifest, never from the current directory), the manifest a new
folder gets, and whether a spec and the code may run in a folder that holds another spec
(:func:`check_against_folder`: the same spec, the same spec under another name, or with
``extend`` one that only adds runs) or other code (:func:`check_provenance`)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from drifteval.campaign import provenance
from drifteval.campaign.errors import CampaignError
from drifteval.campaign.spec import CHECK_INSTALLED, Campaign, parse_campaign, stored_road
from drifteval.campaign.store import MANIFEST_FORMAT, CampaignStore, StoreError, utc_now

DEFAULT_RESULTS = Path("results")


def campaign_folder(campaign: Campaign, results: str | Path = DEFAULT_RESULTS) -> Path:
    return Path(results) / campaign.name


def load_folder_campaign(folder: str | Path, *,
                         check_controllers: str | bool = CHECK_INSTALLED) -> Campaign:
    """The campaign a results folder was run with (its manifest's spec; ``check_controllers``:
    see :func:`~drifteval.campaign.spec.parse_campaign`)."""
    store = CampaignStore(folder)
    if not store.exists():
        raise CampaignError(f"{folder} is not a campaign folder (no manifest.json)")
    manifest = store.read_manifest()
    if not isinstance(manifest.get("spec_text"), str):
        raise StoreError(f"{store.manifest_path} is damaged (no spec_text); nothing was changed: "
                         "restore it, or move the folder away to start afresh")
    with stored_road(manifest["spec"].get("road")):
        campaign = parse_campaign(manifest["spec_text"],
                                  source=f"{store.manifest_path} (spec_text)",
                                  check_controllers=check_controllers)
    if campaign.search is not None or campaign.estimate is not None:
        campaign = campaign.with_points(tuple(store.read_points()))  # the sets run so far
    return campaign


def spec_diff(old: dict[str, Any], new: dict[str, Any], where: str = "") -> list[str]:
    """Differences of two normalised specs as ``[section].key: old -> new`` lines."""
    out = []
    for key in sorted(set(old) | set(new), key=str):
        path = f"{where}.{key}" if where else f"[{key}]"
        a, b = old.get(key, "<absent>"), new.get(key, "<absent>")
        if isinstance(a, dict) and isinstance(b, dict):
            out += spec_diff(a, b, path)
        elif a != b:
            out.append(f"{path}: {a!r} -> {b!r}")
    return out


def same_but_name(old: dict[str, Any], new: dict[str, Any]) -> bool:
    """Whether two normalised specs differ at most in ``[campaign].name``."""
    def unnamed(spec: dict[str, Any]) -> dict[str, Any]:
        section = spec.get("campaign")
        if not isinstance(section, dict):
            return spec
        return {**spec, "campaign": {k: v for k, v in section.items() if k != "name"}}

    return unnamed(old) == unnamed(new)


def _extension_problems(old: dict[str, Any], new: dict[str, Any]) -> list[str]:
    """Why ``new`` is not ``old`` plus runs (empty list: it is)."""
    problems = []
    rest_old = {k: v for k, v in old.items() if k not in ("ice", "grid", "controller")}
    rest_new = {k: v for k, v in new.items() if k not in ("ice", "grid", "controller")}
    for rest in (rest_old, rest_new):  # a new description changes no run
        rest["campaign"] = {k: v for k, v in rest["campaign"].items() if k != "description"}
    problems += spec_diff(rest_old, rest_new)
    ice_old = {k: v for k, v in old["ice"].items() if k != "sets"}
    ice_new = {k: v for k, v in new["ice"].items() if k != "sets"}
    problems += spec_diff({"ice": ice_old}, {"ice": ice_new})
    if new["ice"]["sets"] < old["ice"]["sets"]:
        problems.append(f"[ice].sets: {old['ice']['sets']} -> {new['ice']['sets']} (fewer)")
    for key in ("controller", "v_ref_mps"):
        missing = [x for x in old["grid"][key] if x not in new["grid"][key]]
        if missing:
            problems.append(f"[grid].{key}: drops {missing}")
    for name in old["grid"]["controller"]:
        a, b = old["controller"].get(name, {}), new["controller"].get(name, {})
        if a != b:
            problems += spec_diff({"controller": {name: a}}, {"controller": {name: b}})
    return problems


def new_manifest(campaign: Campaign, n_runs: int, prov: dict[str, Any]) -> dict[str, Any]:
    """The manifest of a new folder of ``campaign`` (``n_runs`` expected runs, this process's
    provenance ``prov``)."""
    return {
        "format": MANIFEST_FORMAT,
        "campaign": campaign.name,
        "spec_source": campaign.source,
        "spec_text": campaign.text,
        "spec": campaign.to_dict(),
        "spec_hash": campaign.spec_hash(),
        "n_runs": n_runs,
        "drifteval_version": prov["drifteval_version"],
        "git_commit": prov["git_commit"],
        "source_hash": prov["source_hash"],
        "provenance": prov,
        "provenance_history": [],
        "created_at": utc_now(),
        "updated_at": utc_now(),
        "history": [],
    }


def check_provenance(manifest: dict[str, Any], prov: dict[str, Any], *, folder: Path,
                     allow_code_change: bool) -> str | None:
    """Raise :class:`CampaignError` if ``prov`` (this process) differs from the provenance the
    folder was run with, unless ``allow_code_change``; then a note saying what changed."""
    changed = provenance.changes(provenance.of_manifest(manifest), prov)
    if not changed:
        return None
    if not allow_code_change:
        raise CampaignError(f"{folder} was run with other code: {'; '.join(changed)}; resuming "
                            f"would mix rows of two code versions: run it with the code it was "
                            f"started with, use another --results folder, or pass "
                            f"--allow-code-change to mix them (the tables will say so)")
    return f"mixing provenance in {folder} (--allow-code-change): {'; '.join(changed)}"


def check_against_folder(campaign: Campaign, store: CampaignStore, *, extend: bool,
                         manifest: dict[str, Any] | None = None,
                         resuming: bool = False) -> str | None:
    """Raise :class:`CampaignError` if the folder holds another spec that ``extend`` does not
    allow; a note if the spec will be extended. A folder whose manifest names another campaign
    (a renamed or copied folder) is accepted only for the same spec under the other name
    (:func:`same_but_name`). ``resuming``: the spec is the folder's own (``drifteval resume``),
    so the hints name what resume can do."""
    if manifest is None:
        if not store.exists():
            return None
        manifest = store.read_manifest()
    old, new = manifest["spec"], campaign.to_dict()
    if old == new:
        return None
    named = old.get("campaign", {}).get("name") if isinstance(old.get("campaign"), dict) else None
    if named != campaign.name:
        if same_but_name(old, new):
            return None
        raise CampaignError(f"{store.folder} holds the campaign {named!r} (its manifest), not "
                            f"{campaign.name!r}, and the specs differ in more than the name: "
                            f"{'; '.join(spec_diff(old, new))}; use another --results folder")
    diffs = _with_files(spec_diff(old, new), campaign)
    problems = _with_files(_extension_problems(old, new), campaign)
    where = f"{store.folder} was started with a different spec"
    if resuming:
        where = (f"{store.manifest_path} holds two different specs (its 'spec' and its "
                 f"'spec_text')")
    if not extend:
        hint = ("; it only adds runs: rerun with --extend to add them" if not problems else
                "; use another [campaign].name (or another --results folder) for a new campaign")
        if resuming:
            hint = ("; restore the manifest, or add the runs with 'drifteval run SPEC --results "
                    f"{store.folder.parent} --extend' from the spec you want")
        raise CampaignError(f"{where}: {'; '.join(diffs)}{hint}")
    if problems:
        raise CampaignError(f"{where}, and --extend only allows added ice sets, speeds or "
                            f"controllers: {'; '.join(problems)}")
    return f"extending {store.folder}: {'; '.join(diffs)}"


def _with_files(diffs: list[str], campaign: Campaign) -> list[str]:
    """``diffs`` saying, on the first ``[road]`` line, the file the spec's road was read from:
    a changed knots file shows as a changed road."""
    if campaign.road_file is None:
        return diffs
    for k, line in enumerate(diffs):
        if line.startswith("[road]"):
            return [*diffs[:k], f"{line} (the spec's [road] knots_file {campaign.road_file} "
                                f"is not the file the folder was started with)", *diffs[k + 1:]]
    return diffs
