"""docs/interfaces.md is true: its spec examples parse, its columns are in real rows."""

import re
from pathlib import Path

from drifteval.campaign.expand import expand
from drifteval.campaign.runner import config_columns
from drifteval.campaign.spec import parse_campaign
from drifteval.campaign.provenance import ROW_COLUMNS as PROVENANCE_ROW_COLUMNS
from drifteval.sim.metrics import METRIC_COLUMNS

DOC = (Path(__file__).resolve().parent.parent / "docs" / "interfaces.md").read_text()
BLOCKS = re.findall(r"```toml\n(.*?)```", DOC, flags=re.S)


def test_the_documented_spec_parses_and_expands():
    full, other, sensitivity = BLOCKS
    campaign = parse_campaign(full, "docs/interfaces.md")
    assert campaign.arm_names == ("mpc", "mpc-nodrift", "esc") and campaign.baseline_arm == "esc"
    assert campaign.options_for("mpc-nodrift") == {"W_e": 5.0, "beta_max_deg": 10}
    runs = expand(campaign)
    # sets, car, arms, speeds, latencies, believed yaw inertias
    assert len(runs) == 20 * 2 * 3 * 2 * 3 * 2 == campaign.n_runs
    assert campaign.belief_fields == ("C_r", "I_z", "a", "b")
    assert {r.grid_point for r in runs} == {f"loop.latency_s={x:g}, belief.I_z=x{f:g}"
                                            for x in (0, 0.02, 0.04) for f in (0.75, 1.25)}
    s3 = full.replace('kind = "s2"', 'kind = "s3"').replace("distance_m = 800", "distance_m = 380")
    s3 = s3.replace("s0_m, v0_mps,", "v0_mps,").replace("[vehicle]", other + "\n[vehicle]")
    assert parse_campaign(s3).other_grid == [{"ice_s_m": 480.0}, {"ice_s_m": 500.0}]
    sens = full.replace("sets = 20 ", "").replace("[vehicle]", sensitivity + "\n[vehicle]")
    sens = sens.replace('"mpc.W_e"', '"mpc-nodrift.W_e"')
    assert parse_campaign(sens).sets == 10 * (4 + 1)


def test_the_documented_columns_are_in_a_row():
    campaign = parse_campaign(BLOCKS[0])
    row = config_columns(expand(campaign)[0])
    # an estimate's draw adds its sample columns (drifteval.analysis.adaptive's points)
    import dataclasses
    import json

    drawn = dataclasses.replace(expand(campaign)[0], sample_json=json.dumps(
        {"sample_stage": 0, "sample_log_p": -1.0, "sample_log_q": -1.0}))
    row.update(config_columns(drawn))
    table = DOC.split("## 3. The columns of a run row")[1].split("\n## ")[0]
    cells = [c for c in re.findall(r"^\| (.*?) \|", table, flags=re.M)
             if not c.startswith("the keys")]  # the controller's own: see test_plugins_arms
    names = [n for cell in cells for n in re.findall(r"`([^`]+)`", cell)]
    concrete = [n.replace("<field>", "C_r").replace("<channel>", "e_m") for n in names
                if "<parameter>" not in n and "other_" not in n]
    known = {**row, **dict.fromkeys(METRIC_COLUMNS)}
    for j in range(8):  # patch<j>_...: a column of some patch of the documented spec
        known.update({k.replace(f"patch{j}_", "patch<j>_"): v for k, v in row.items()
                      if k.startswith(f"patch{j}_")})
    for name in concrete:
        for col in (c.strip() for c in name.split(",")):
            if col and col != "..." and not col.startswith("mpc_") and not col.startswith("esc_"):
                if col in ("status", "message", "error", "drifteval_version", "host",
                           "worker_pid", "started_at", "wall_time_s", "ok", "diverged",
                           "solver_failed", "void", "worker_died", "timeout", "worker_core",
                           "batch_size", "batch_id",
                           *PROVENANCE_ROW_COLUMNS):
                    continue  # set by the runner / store after the run
                assert col in known, col
    # the provenance the page lists is what a row carries
    documented = {n.strip() for cell in cells for c in re.findall(r"`([^`]+)`", cell)
                  for n in c.split(",")}
    assert set(PROVENANCE_ROW_COLUMNS) <= documented
