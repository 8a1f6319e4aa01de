"""Disk cache of the model side's backbone embeddings (the templates through the network).

Embedding an object's templates is most of preparing it (~1-3 s per object and network on
the CPU, against ~0.3 s per estimate), and every process that meets the object pays it: each
sweep worker, each rerun. The embedding is a pure function of the network's parameters and the
model cloud's inputs, so it is cached under a key hashing both: new weights, templates, points
or descriptors make a new entry, never a stale hit.

Entries live in ``$WALDO_BENCH_CACHE/embeddings`` (``atomic_files.default_cache_root``), one
``.npy`` per (network, object), written atomically; an unreadable entry is rebuilt with a
warning. Only networks loaded from a weights file are cached (a random or in-memory network is
someone's experiment, not a reusable artefact).
"""

from __future__ import annotations

import hashlib
import logging
from pathlib import Path

import numpy as np
import torch

from atomic_files import default_cache_root, save_npy_atomic
from waldo.matching import ModelCloud

__all__ = ["network_digest", "embedding_path", "load_embedding", "store_embedding"]

logger = logging.getLogger(__name__)

#: bump when the embedding's definition changes without its inputs changing
_VERSION = "emb-v1"


def network_digest(net: torch.nn.Module) -> str:
    """SHA-256 over the network's parameter and buffer names, shapes, dtypes and values."""
    h = hashlib.sha256()
    for name, tensor in net.state_dict().items():
        t = tensor.detach().cpu().contiguous()
        h.update(f"{name}|{tuple(t.shape)}|{t.dtype}|".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


def embedding_path(net_digest: str, cloud: ModelCloud, cache_dir: Path | None = None) -> Path:
    """Where the embedding of ``cloud`` by the network ``net_digest`` is kept."""
    h = hashlib.sha256(f"{_VERSION}|{net_digest}|{cloud.radius_mm!r}".encode())
    for array in (cloud.crops, cloud.view, cloud.uv, cloud.rgb, cloud.descriptors, cloud.points, cloud.normals):
        a = np.ascontiguousarray(array)
        h.update(f"{a.dtype}|{a.shape}|".encode())
        h.update(a.tobytes())
    root = cache_dir if cache_dir is not None else default_cache_root() / "embeddings"
    return root / f"{_VERSION}-{h.hexdigest()[:32]}.npy"


def load_embedding(path: Path) -> torch.Tensor | None:
    """The cached (1, Nm, width) embedding, or None when absent or unreadable (then rebuilt)."""
    if not path.is_file():
        return None
    try:
        array = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError) as exc:
        logger.warning("embedding cache entry %s is unreadable (%s); rebuilding it", path, exc)
        return None
    if array.ndim != 3 or array.shape[0] != 1 or array.dtype != np.float32:
        logger.warning("embedding cache entry %s holds %s %s, not (1, N, width) float32; rebuilding it", path, array.dtype, array.shape)
        return None
    return torch.from_numpy(array)


def store_embedding(path: Path, emb: torch.Tensor) -> None:
    """Write ``emb`` atomically; a cache that cannot be written costs only speed (a warning)."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        save_npy_atomic(path, emb.detach().cpu().numpy().astype(np.float32, copy=False))
    except OSError as exc:
        logger.warning("could not write the embedding cache entry %s (%s); the next process embeds the model again", path, exc)
