"""The fixed names the campaign layer accepts from its callers: the output formats of its tables
and queries, the pool backends.

A leaf module (it imports nothing), so a command line can offer them as choices without loading
pandas, pyarrow or DuckDB.
"""

TABLE_FORMATS = ("text", "md", "csv", "json")  # campaign.aggregate.format_frame
QUERY_FORMATS = ("text", "csv", "json")
BACKENDS = ("loky", "dask")  # campaign.launch.launch: local worker processes or a Dask cluster
