"""The fixed names the campaign layer accepts from its callers: the output formats of its tables
and queries, the pool backends.

A leaf module (it imports nothing), so a command line can offer them as choices without loading
pandas, pyarrow or DuckDB.
"""

TABLE_FORMATS = ("text", "md", "csv", "json")  # campaign.aggregate.format_frame
QUERY_FORMATS = ("text", "csv", "json")
# campaign.launch.launch: worker processes on this machine, or a Dask cluster
BACKENDS = ("local", "dask")
# Other names accepted for a backend: "loky", the local backend's former name (it never used
# joblib's loky: its workers are spawned multiprocessing processes).
BACKEND_ALIASES = {"loky": "local"}


def backend_name(name: str) -> str | None:
    """The backend of :data:`BACKENDS` that ``name`` names (an alias resolved), else None."""
    name = BACKEND_ALIASES.get(name, name)
    return name if name in BACKENDS else None
