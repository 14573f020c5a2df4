from softnav.cli import app

app(prog_name="softnav")
