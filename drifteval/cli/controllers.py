"""``drifteval controllers``: what ``--controller`` and a spec's ``controller`` accept."""

from __future__ import annotations

import json

import typer

from drifteval.cli._common import App
from drifteval.cli._inputs import JsonOpt

app = App()


def _listing() -> list[dict]:
    """Each built-in and installed controller with its declared options (or why it does not
    load), as JSON-ready dicts."""
    from drifteval.control.registry import ControllerError, available

    listing = []
    for info in available():
        entry = {"name": info.ref, "source": info.source, "factory": info.target}
        try:
            entry.update(doc=info.doc, options=[
                {"name": o.name, "type": o.kind, "default": o.default, "allowed": o.allowed(),
                 "doc": o.doc} for o in info.options])
        except ControllerError as err:
            entry.update(error=str(err), options=[])
        listing.append(entry)
    return listing


@app.command("controllers")
def controllers_cmd(as_json: JsonOpt = False) -> None:
    """List the controllers available here (built-in and installed plugins) with their options.

    Each option with its type, range and default. Any 'package.module:factory' import path works
    too."""
    listing = _listing()
    if as_json:
        typer.echo(json.dumps(listing, default=str))
        return
    from rich.console import Console
    from rich.table import Table

    console = Console(width=max(Console().width, 130))
    for entry in listing:
        console.print(f"{entry['name']}  ({entry['source']}: {entry['factory']})", style="bold",
                      highlight=False)
        if "error" in entry:
            console.print(f"  cannot load: {entry['error']}", highlight=False)
            continue
        if entry["doc"]:
            console.print(f"  {entry['doc']}", highlight=False)
        table = Table(show_header=True, header_style="bold", box=None, pad_edge=False)
        for col in ("option", "type", "default", "allowed", "about"):
            table.add_column(col, overflow="fold")
        for o in entry["options"]:
            about = o["doc"].split("; ")[0]
            table.add_row(o["name"], o["type"], str(o["default"]), o["allowed"],
                          about if len(about) <= 60 else about[:57] + "...")
        console.print(table)
        console.print()
