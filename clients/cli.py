"""The `lidarplace` command line: one module per command group, registered here."""

import typer

from lidarplace.clients import (
    cli_build,
    cli_config,
    cli_evaluate,
    cli_pose,
    cli_remote,
    cli_scan,
    cli_serve,
    cli_simulate,
    cli_train,
)
from lidarplace.models.allocator import keep_freed_memory

app = typer.Typer(no_args_is_help=True, help="LiDAR place recognition.", pretty_exceptions_enable=False)


@app.callback()
def _process() -> None:
    # process-wide settings, made once here at the command line's entry for every command (not when a
    # component is built)
    keep_freed_memory()

app.add_typer(cli_scan.app, name="scan")
app.command()(cli_serve.serve)
app.add_typer(cli_serve.apikey, name="apikey")
cli_remote.register(app)
app.command()(cli_build.build)
cli_evaluate.register(app)
app.command()(cli_simulate.simulate)
cli_pose.register(app)
app.command()(cli_train.train)
app.command()(cli_train.adapt)
app.add_typer(cli_config.app, name="config")
