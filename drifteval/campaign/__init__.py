"""Campaigns: spec -> runs -> pool -> store -> tables (docs/design.md, "Data flow").

The modules, one line each:

- :mod:`~drifteval.campaign.spec`: ``load_campaign(path) -> Campaign``, the spec read from TOML
  and validated once (:class:`~drifteval.campaign.spec.SpecError` names file, key and allowed
  values); its submodules:

  - :mod:`~drifteval.campaign.spec.types`: the frozen dataclasses of a parsed spec, its error;
  - :mod:`~drifteval.campaign.spec.models`: the spec's shape as pydantic models, and the one
    translator of their errors;
  - :mod:`~drifteval.campaign.spec.checks`: what joins sections, and the scenarios built at
    every corner of the varied ranges;
  - :mod:`~drifteval.campaign.spec.sets`: [failure], [search], [estimate], [[fixed_sets]]:
    how the sets are chosen;
  - :mod:`~drifteval.campaign.spec.controllers`: the arms' controllers, and the import-path
    arms that are code;
  - :mod:`~drifteval.campaign.spec.beliefs`: the [belief] section and the arms' beliefs;

- :mod:`~drifteval.campaign.expand`: ``expand(campaign) -> [RunSpec]``, each set's draws, stable
  run ids;
- :mod:`~drifteval.campaign.seeding`: the first draw of numpy's ``default_rng(key)`` for a block
  of keys, without a Generator (numpy's SeedSequence and PCG64 written out);
- :mod:`~drifteval.campaign.given_sets`: the sets whose values are given (a design point, a
  search's or an estimate's point, a fixed set);
- :mod:`~drifteval.campaign.expand_beliefs`: the believed car of each arm of a set;
- :mod:`~drifteval.campaign.run_json`: a run's scenario JSON and its id's canonical JSON,
  assembled from fixed text;
- :mod:`~drifteval.campaign.hashing`: canonical JSON and content hashes (run ids, spec hashes);
- :mod:`~drifteval.campaign.runner`: ``run_task([RunSpec]) -> [RunResult]``, the top-level
  function the workers run (a batch of device runs of one ``batch_key``, or one run), and
  ``run_one(RunSpec)``, a task of one run;
- :mod:`~drifteval.campaign.pool`: ``run_pool(specs, jobs=, on_result=)``, the runs handed to
  one backend (:class:`~drifteval.campaign.pool.tasks.Backend`); its submodules:

  - :mod:`~drifteval.campaign.pool.tasks`: the tasks, their time limits, the backend protocol;
  - :mod:`~drifteval.campaign.pool.inline`: ``--jobs 1``, the tasks in this process;
  - :mod:`~drifteval.campaign.pool.local`: ``--jobs N``, spawned worker processes here;
  - :mod:`~drifteval.campaign.pool.remote`: the tasks through joblib's active backend (Dask's
    or another);
  - :mod:`~drifteval.campaign.pool.dask`: the executor ``dask``: a Dask cluster connected and
    its workers set up;
  - :mod:`~drifteval.campaign.pool.progress`: the pool's progress, in runs;
  - :mod:`~drifteval.campaign.pool.signals`: Ctrl-C and SIGTERM around a pool;

- :mod:`~drifteval.campaign.errors`: the errors launch and the Dask executor share;
- :mod:`~drifteval.campaign.store`: ``CampaignStore(folder)``, atomic files, manifest, lock;
- :mod:`~drifteval.campaign.schema`: the run rows' schema (``run_schema``, ``CampaignSchema``)
  and the checks of a run, part or trace file;
- :mod:`~drifteval.campaign.provenance`: what computed a row (the sources, the packages);
- :mod:`~drifteval.campaign.aggregate`: Table I, status, text/md/csv/json;
- :mod:`~drifteval.campaign.intervals`: the exact (Clopper-Pearson) intervals of the summary's
  counts;
- :mod:`~drifteval.campaign.query`: ``drifteval query``, read-only DuckDB SQL over a folder;
- :mod:`~drifteval.campaign.check`: ``drifteval check``, what the next launch would repair;
- :mod:`~drifteval.campaign.folder`: a campaign's results folder and its manifest: the campaign a
  folder holds, and whether a spec and the code may run in it;
- :mod:`~drifteval.campaign.planning`: what a launch would do: the runs expected, done, failed
  (:class:`~drifteval.campaign.planning.Plan`), and the dry run's lines;
- :mod:`~drifteval.campaign.launch`: ``launch(campaign, results, jobs=, executor=)``: lock,
  resume or extend, run what is missing, write the tables;
- :mod:`~drifteval.campaign.choices`: the fixed names callers may pass (table and query formats,
  executors);

"Backend" is the pool's word (the object that carries out the tasks); where the runs go, the
user's choice (``--executor local|dask``), is the executor.

Nothing here is imported by ``vehicle/``, ``scenario/``, ``control/`` or ``sim/``.
"""
