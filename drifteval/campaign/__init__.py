"""Campaigns: spec -> runs -> pool -> store -> tables (docs/design.md, "Data flow").

- :mod:`~drifteval.campaign.spec`: ``load_campaign(path) -> Campaign`` (TOML, validated once;
  :class:`~drifteval.campaign.spec.SpecError` names file, key and allowed values);
- :mod:`~drifteval.campaign.expand`: ``expand(campaign) -> [RunSpec]``, seeded ice sets, stable
  run ids;
- :mod:`~drifteval.campaign.runner`: ``run_task([RunSpec]) -> [RunResult]``, the top-level
  function the workers run (a batch of device runs of one ``batch_key``, or one run), and
  ``run_one(RunSpec)``, a task of one run;
- :mod:`~drifteval.campaign.pool`: ``run_pool(specs, jobs=, on_result=)`` on the local pool of
  spawned workers, inline (``--jobs 1``), or on Dask or another joblib backend;
- :mod:`~drifteval.campaign.errors`: the errors launch and the Dask backend share;
- :mod:`~drifteval.campaign.store`: ``CampaignStore(folder)``, atomic files, manifest, lock;
- :mod:`~drifteval.campaign.schema`: the run rows' schema (``run_schema``, ``CampaignSchema``)
  and the checks of a run, part or trace file;
- :mod:`~drifteval.campaign.aggregate`: Table I, status, DuckDB queries, text/md/csv/json;
- :mod:`~drifteval.campaign.launch`: ``launch(campaign, results, jobs=)``: lock, resume or
  extend, run what is missing, write the tables.

Nothing here is imported by ``vehicle/``, ``scenario/``, ``control/`` or ``sim/``.
"""
