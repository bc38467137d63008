"""The shipped model: ``sfpt_default.safetensors`` (see MODEL_CARD.md beside it)."""

from pathlib import Path

DEFAULT_WEIGHTS = Path(__file__).with_name("sfpt_default.safetensors")
