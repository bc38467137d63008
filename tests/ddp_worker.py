"""Helper process for test_train.py's DDP test: train from a JSON config, then save this rank's
parameters (run standalone for one process, or under torchrun for several)."""

import json
import os
import sys
from pathlib import Path

import torch

from sfpt_warp.checkpoint import save_tensors
from sfpt_warp.train import TrainConfig, train


def main(path: str) -> None:
    cfg = TrainConfig(**json.loads(Path(path).read_text()))
    torch.set_num_threads(1)
    model = train(cfg).model
    if "RANK" in os.environ:
        rank = int(os.environ["RANK"])
        save_tensors(Path(cfg.out_dir).parent / f"rank{rank}.safetensors",
                     {f"model.{k}": v for k, v in model.state_dict().items()})
        if torch.distributed.is_initialized():
            torch.distributed.destroy_process_group()


if __name__ == "__main__":
    main(sys.argv[1])
