"""The fixed names the campaign layer accepts from its callers: the output formats of its tables
and queries, and the executors (where a launch's runs go).

It imports only :mod:`.deprecation`, a leaf, so a command line can offer these as choices
without loading pandas, pyarrow or DuckDB.

An executor is the user's choice of where the runs go; the pool then picks the backend
(:class:`drifteval.campaign.pool.tasks.Backend`) that carries them out. The choice was called
"backend" before 0.1.0: :data:`BACKENDS`, :data:`BACKEND_ALIASES` and :func:`backend_name` are
its deprecated names.
"""

from drifteval._deprecation import former_names

TABLE_FORMATS = ("text", "md", "csv", "json")  # campaign.aggregate.format_frame
QUERY_FORMATS = ("text", "csv", "json")
# campaign.launch.launch: worker processes on this machine, or a Dask cluster
EXECUTORS = ("local", "dask")
# Other names accepted for an executor: "loky", the local executor's former name (it never used
# joblib's loky: its workers are spawned multiprocessing processes).
EXECUTOR_ALIASES = {"loky": "local"}


def executor_name(name: str) -> str | None:
    """The executor of :data:`EXECUTORS` that ``name`` names (an alias resolved), else None."""
    name = EXECUTOR_ALIASES.get(name, name)
    return name if name in EXECUTORS else None


__getattr__ = former_names(__name__, {
    "BACKENDS": ("EXECUTORS", lambda: EXECUTORS),
    "BACKEND_ALIASES": ("EXECUTOR_ALIASES", lambda: EXECUTOR_ALIASES),
    "backend_name": ("executor_name", lambda: executor_name),
})
