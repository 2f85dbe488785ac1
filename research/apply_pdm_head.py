"""The PDM head's stage on a finished run, as training with ``model.pdm_head`` would run it (results/pdm_choice/).

The PDM and refine heads are frozen during the steps, so a run trained with ``model.pdm_head=true`` takes the
same steps as the run without it; only the stages after them differ. This script takes a finished run's planner,
fits the PDM head (``train/pdm_stage.py``) once, then for each weight refits the refine head from its
initialisation on the PDM head's choices, and writes ``OUT/pdm_w<W>.safetensors``. Without the PDM head the
same procedure gives back the run's own refine head bit for bit.

Usage: ``python research/apply_pdm_head.py RUN_DIR DATA OUT W [W ...]`` (RUN_DIR holds the run's metrics.json).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import lightning as L

from dynflowdrive.config import apply_overrides, config_from_dict, config_to_dict
from dynflowdrive.data.sources import open_split
from dynflowdrive.train.checkpoint import read_checkpoint, save_checkpoint
from dynflowdrive.train.loop import prepare_trunk
from dynflowdrive.train.module import PlannerModule
from dynflowdrive.train.pdm_stage import fit_pdm_head
from dynflowdrive.train.refine_stage import fit_refine_head


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path)
    parser.add_argument("data")
    parser.add_argument("out", type=Path)
    parser.add_argument("weights", nargs="+", type=float)
    args = parser.parse_args()
    record = json.loads((args.run / "metrics.json").read_text())
    state, sidecar = read_checkpoint(Path(record["checkpoint"]).with_suffix(""))
    stored = config_to_dict(config_from_dict(sidecar["config"]))

    def with_weight(weight: float):
        return config_from_dict(apply_overrides(stored, ["model.pdm_head=true", f"model.pdm_weight={weight}"]))

    config = with_weight(args.weights[0])
    L.seed_everything(config.seed, verbose=False)  # as training does before building the module
    module = PlannerModule(config)
    fresh = module.planner.state_dict()
    refine_init = {name: tensor.clone() for name, tensor in fresh.items() if name.startswith("refine_head.")}
    module.planner.load_state_dict({**fresh, **{k: v for k, v in state.items() if not k.startswith("refine_head.")}})
    train = open_split(config, "train", args.data)
    prepare_trunk(module, config, (train,), verbose=False)
    pdm = fit_pdm_head(module.planner, train, config, progress=True)  # its fit does not depend on the weight
    for weight in args.weights:
        module.planner.pdm_head.weight = weight
        module.planner.load_state_dict({**module.planner.state_dict(), **refine_init})
        refine = fit_refine_head(module.planner, train, with_weight(weight), progress=True)
        path = save_checkpoint(args.out / f"pdm_w{weight:g}", module.planner, with_weight(weight),
                               {"train/pdm_stage": pdm[-1], "train/refine_stage": refine[-1]})
        print(path)


if __name__ == "__main__":
    main()
