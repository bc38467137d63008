"""Every shipped training config parses, and its parts fit together (no data needed)."""

from __future__ import annotations

from pathlib import Path

import pytest

from sfpt_warp.losses import LossConfig
from sfpt_warp.train import FREEZABLE, TrainConfig, lr_at

CONFIGS = sorted((Path(__file__).resolve().parents[1] / "configs").glob("*.json"))


def test_there_are_configs():
    assert len(CONFIGS) >= 5


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.name)
def test_config_is_consistent(path):
    cfg = TrainConfig.from_json(path)  # unknown keys are an InputError
    assert cfg.sources and set(cfg.mix) <= set(cfg.sources), (cfg.mix, list(cfg.sources))
    assert abs(sum(cfg.mix.values()) - 1.0) < 1e-6
    assert all(spec.get("kind") in ("anny", "rest_only", "character_pairs", "toy") for spec in cfg.sources.values())
    assert all(spec.get("kind") == "anny" for spec in cfg.val_sources.values())
    assert set(cfg.freeze) <= set(FREEZABLE) and set(cfg.norm_eval) <= set(FREEZABLE)
    assert not set(cfg.freeze) >= set(FREEZABLE), "everything frozen: nothing would train"
    LossConfig(**cfg.loss)
    assert cfg.steps > 0 and cfg.batch_size > 0 and 0 < lr_at(cfg, 0) <= cfg.lr
    assert cfg.out_dir.startswith("runs/")


def test_configs_named_in_the_cli_help_exist():
    """The `sfpt --help` and `sfpt train --help` examples name configs of this repository."""
    import re

    from sfpt_warp.cli import build_parser

    parser = build_parser()
    train = next(a for a in parser._subparsers._group_actions if a.dest == "command").choices["train"]
    named = set(re.findall(r"configs/[\w.]+\.json", parser.format_help() + train.format_help()))
    assert len(named) >= 3, named
    for rel in sorted(named):
        assert (CONFIGS[0].parent.parent / rel).is_file(), rel
