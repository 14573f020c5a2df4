"""``python -m softnav``: the Typer app of :mod:`softnav.cli`."""

from softnav.cli import app

app(prog_name="softnav")
