"""Atomic safetensors checkpoints: model + optimiser tensors in .safetensors, state in .json.

No pickle anywhere: a checkpoint is a ``.safetensors`` file (tensors only) and a ``.json`` file
(step counters, config, RNG seeds). Both are written to a temporary file in the same folder and
moved into place with ``os.replace``, so a run killed at any moment leaves either the previous
checkpoint or the new one, never a torn file.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

from .atomic import atomic_path, write_atomic
from .errors import InputError


def save_tensors(path: str | os.PathLike, tensors: dict[str, torch.Tensor], metadata: dict | None = None) -> None:
    """Write ``tensors`` to ``path`` (.safetensors) atomically; ``metadata`` values become strings."""
    flat = {k: v.detach().to("cpu").contiguous() for k, v in tensors.items()}
    meta = None if metadata is None else {k: str(v) for k, v in metadata.items()}
    with atomic_path(path) as tmp:
        save_file(flat, tmp, metadata=meta)


def _read(path: str | os.PathLike, read):
    """``read(str path)`` on a .safetensors file, with the file named in an InputError when it is
    missing or not readable (safetensors raises several types for corrupt files)."""
    p = Path(path)
    if not p.is_file():
        raise InputError("weights file not found", path=p)
    try:
        return read(str(p))
    except Exception as e:  # noqa: BLE001
        raise InputError(f"not a readable .safetensors file ({type(e).__name__}: {e})", path=p) from None


def load_tensors(path: str | os.PathLike, device: str | torch.device = "cpu") -> dict[str, torch.Tensor]:
    """Read a .safetensors file (never a pickle); raises InputError naming the file if it is bad."""
    return _read(path, lambda p: load_file(p, device=str(device)))


def load_metadata(path: str | os.PathLike) -> dict[str, str]:
    """The string metadata of a .safetensors file (header only, no tensors read); InputError if bad."""
    from safetensors import safe_open

    def header(p: str) -> dict[str, str]:
        with safe_open(p, framework="pt") as f:
            return dict(f.metadata() or {})

    return _read(path, header)


def network_tensors(tensors: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The network's state dict from a weights file's tensors: a bare state dict as it is, a
    training checkpoint (``model.``-prefixed network tensors beside ``optim.`` ones) without them."""
    if tensors and all(k.startswith("model.") for k in tensors if not k.startswith("optim.")):
        return {k[len("model."):]: v for k, v in tensors.items() if k.startswith("model.")}
    return tensors


def load_fitting(model: torch.nn.Module, tensors: dict[str, torch.Tensor], path: str | os.PathLike,
                 what: str = "weights") -> None:
    """``model.load_state_dict(tensors)`` after checking that they fit: the same keys and shapes.

    Raises InputError naming ``path`` with the counts (and first examples) of missing, unexpected
    and mis-shaped tensors, instead of torch's long RuntimeError."""
    own = model.state_dict()
    missing = sorted(set(own) - set(tensors))
    unexpected = sorted(set(tensors) - set(own))
    bad = [k for k in own if k in tensors and tuple(own[k].shape) != tuple(tensors[k].shape)]
    if missing or unexpected or bad:
        raise InputError(f"{what} do not fit the SFPT network: {len(missing)} missing (e.g. "
                         f"{missing[:2]}), {len(unexpected)} unexpected (e.g. {unexpected[:2]}), "
                         f"{len(bad)} with other shapes (e.g. {bad[:2]})", path=path)
    model.load_state_dict(tensors)


def save_json(path: str | os.PathLike, obj) -> None:
    """Write ``obj`` as pretty JSON atomically."""
    text = json.dumps(obj, indent=2, sort_keys=True)
    write_atomic(path, text)


def optimizer_tensors(opt: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], dict]:
    """Split an optimiser's state_dict into tensors (for safetensors) and plain JSON state."""
    sd = opt.state_dict()
    tensors, scalars = {}, {}
    for pid, st in sd["state"].items():
        for k, v in st.items():
            if torch.is_tensor(v):
                tensors[f"optim.{pid}.{k}"] = v
            else:
                scalars[f"{pid}.{k}"] = v
    return tensors, {"param_groups": sd["param_groups"], "scalars": scalars}


def load_optimizer(opt: torch.optim.Optimizer, tensors: dict[str, torch.Tensor], state: dict) -> None:
    """Inverse of :func:`optimizer_tensors`."""
    st: dict[int, dict] = {}
    for name, v in tensors.items():
        if not name.startswith("optim."):
            continue
        _, pid, k = name.split(".", 2)
        st.setdefault(int(pid), {})[k] = v
    for key, v in state["scalars"].items():
        pid, k = key.split(".", 1)
        st.setdefault(int(pid), {})[k] = v
    opt.load_state_dict({"state": st, "param_groups": state["param_groups"]})
