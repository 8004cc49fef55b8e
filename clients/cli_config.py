"""`lidarplace config show NAME`: the fields of a configuration, their types, defaults and descriptions, as JSON.

Every command that takes `--config FILE` and `--set FIELD=VALUE` names the configuration here whose fields they
set (`lidarplace.config`)."""

from __future__ import annotations

import importlib
import json

import typer

from lidarplace.config import describe

# name -> (what it configures, "module:attribute" of the model, or of a learned encoder whose network and
# preprocess models are shown); imported only when shown (some import torch or open3d)
CONFIGS = {
    "train": ("`lidarplace train`: metric learning of bspr or logpr", "lidarplace.training.config:TrainConfig"),
    "adapt": ("`lidarplace adapt`: the bundled bspr weights fine-tuned on your own drive",
              "lidarplace.training.adapt:AdaptConfig"),
    "localise": ("how a query is answered (top_n, verify_top, ...)", "lidarplace.localisation.locate:LocaliseConfig"),
    "train-pose-scr": ("`lidarplace train-pose` (scene-coordinates); the model's fields under model",
                       "lidarplace.training.scene_coordinates:ScrTrainingConfig"),
    "train-pose-apr": ("`lidarplace train-pose --method apr` (the cpu preset's sizes); the model's fields under "
                       "model", "lidarplace.training.apr:TrainingConfig"),
    "registration": ("registration and verification of retrieved places",
                     "lidarplace.localisation.verify:RegistrationConfig"),
    "scancontext": ("encoder options of scancontext (build --option, evaluate --encoder-option)",
                    "lidarplace.models.scancontext:ScanContextConfig"),
    "bspr": ("encoder options of bspr: network and preprocess (build --option, train --set network./preprocess.)",
             "lidarplace.models.bspr:BSPR"),
    "logpr": ("encoder options of logpr: network and preprocess (build --option, train --set network./preprocess.)",
              "lidarplace.models.logpr:LoGPR"),
    "protocol": ("an evaluation protocol's fields (evaluate --protocol NAME --set FIELD=VALUE; the presets' values "
                 "in DESIGN.md)", "lidarplace.evaluation.protocols:Protocol"),
}

app = typer.Typer(no_args_is_help=True, help="Configurations: the fields that --config FILE and --set FIELD=VALUE "
                                             "take.")


def fields_of(name: str) -> dict:
    """The description of configuration `name`, as `config show` prints it."""
    what, target = CONFIGS[name]
    module, attribute = target.split(":")
    model = getattr(importlib.import_module(module), attribute)
    if hasattr(model, "network_config"):  # a learned encoder: its two option sets
        fields = {"network": {"type": model.network_config.__name__, "fields": describe(model.network_config)},
                  "preprocess": {"type": model.preprocess_config.__name__,
                                 "fields": describe(model.preprocess_config)}}
        if model.view_options:
            what += f"; view options, which any checkpoint takes: {', '.join(model.view_options)}"
        return {"name": name, "configures": what, "fields": fields}
    return {"name": name, "configures": what, "model": model.__name__, "fields": describe(model)}


@app.command()
def show(name: str = typer.Argument(None, help=f"One of {', '.join(CONFIGS)}; none: list them.")) -> None:
    """Print the fields of a configuration as JSON: type, default and description of each."""
    if name is None:
        typer.echo(json.dumps({key: what for key, (what, _) in CONFIGS.items()}, indent=2))
        return
    if name not in CONFIGS:
        typer.echo(f"error: unknown configuration {name!r}; expected one of {', '.join(CONFIGS)}", err=True)
        raise typer.Exit(code=2)
    typer.echo(json.dumps(fields_of(name), indent=2))
