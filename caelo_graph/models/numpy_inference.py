"""The shipped CAEs' inference without torch: the 2D CAE's response layer (Table 1 layers 1-2) and
the distilled 3D encoder, in numpy (and the compiled kernels), read from the same ``.pt`` files.

A CPU run needs nothing of the CAEs but these two small maps, and torch costs ~190 MiB of memory
and ~1 s of start-up to import; so on the CPU they run here, and torch is imported only to train,
for the Table 2 3D encoder, and on CUDA. The codes and responses equal the torch modules'
(:class:`~caelo_graph.models.cae2d.CAE2D`, :class:`~caelo_graph.models.distilled.DistilledEncoder3D`)
within float32 tolerance (~1e-6 relative), not bit for bit: the sums run in another order.

:func:`read_torch_weights` reads a ``torch.save`` zip archive without torch, through an unpickler
that knows three names (``collections.OrderedDict``, ``torch._utils._rebuild_tensor_v2`` and the
typed storages) and refuses every other, so that a planted file cannot run code (as
``torch.load(weights_only=True)`` refuses it).
"""

from __future__ import annotations

import collections
import io
import pickle
import threading
import zipfile
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np

from caelo_graph.errors import WeightsError

CELLS = 16**3
CODE_DIM = 20

#: torch's typed storages this reader knows, by name: the dtype of their raw bytes.
STORAGES = {"FloatStorage": np.float32, "DoubleStorage": np.float64, "HalfStorage": np.float16,
            "LongStorage": np.int64, "IntStorage": np.int32, "ShortStorage": np.int16,
            "CharStorage": np.int8, "ByteStorage": np.uint8, "BoolStorage": np.bool_}


@dataclass(frozen=True)
class _StorageType:
    dtype: Any


def _rebuild_tensor(storage: np.ndarray, offset: int, size: tuple, stride: tuple, *_: Any) -> np.ndarray:
    """``torch._utils._rebuild_tensor_v2`` for a numpy storage: a C-contiguous copy."""
    if not size:
        return storage[offset].copy()
    span = offset + sum((n - 1) * s for n, s in zip(size, stride)) + 1
    if min(size) > 0 and (offset < 0 or span > len(storage)):
        raise pickle.UnpicklingError("a tensor reaches past its storage")
    view = np.lib.stride_tricks.as_strided(storage[offset:], shape=tuple(size),
                                           strides=tuple(s * storage.itemsize for s in stride))
    return np.ascontiguousarray(view)


class _Unpickler(pickle.Unpickler):
    """``data.pkl`` of a torch archive, with storages read from the archive's ``data/`` entries."""

    def __init__(self, data: bytes, archive: zipfile.ZipFile, prefix: str, limit: int) -> None:
        super().__init__(io.BytesIO(data))
        self.archive, self.prefix, self.limit = archive, prefix, limit

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) == ("collections", "OrderedDict"):
            return collections.OrderedDict
        if (module, name) == ("torch._utils", "_rebuild_tensor_v2"):
            return _rebuild_tensor
        if module == "torch" and name in STORAGES:
            return _StorageType(STORAGES[name])
        raise pickle.UnpicklingError(f"{module}.{name} is not allowed in a weights file")

    def persistent_load(self, pid: Any) -> np.ndarray:
        if not (isinstance(pid, tuple) and len(pid) == 5 and pid[0] == "storage"
                and isinstance(pid[1], _StorageType)):
            raise pickle.UnpicklingError("unknown persistent id")
        dtype, key = np.dtype(pid[1].dtype), str(pid[2])
        info = self.archive.getinfo(f"{self.prefix}data/{key}")
        if info.file_size > self.limit:
            raise pickle.UnpicklingError("a storage larger than the file limit")
        return np.frombuffer(self.archive.read(info), dtype=dtype)


def read_torch_weights(path: str | Path, limit: int = 1 << 30) -> dict[str, Any]:
    """The dict a caelo-graph weights file holds (``{"arch", "activation", "state_dict", "meta"}``)
    with numpy arrays for tensors, read without torch; a one-line :class:`WeightsError` for a
    file that is not a little-endian torch zip archive of only those names."""
    path = Path(path)
    try:
        with zipfile.ZipFile(path) as archive:
            pkl = [n for n in archive.namelist() if n.endswith("/data.pkl") or n == "data.pkl"]
            if len(pkl) != 1:
                raise WeightsError(f"{path}: not a torch weights archive (no data.pkl)")
            prefix = pkl[0][: -len("data.pkl")]
            order = f"{prefix}byteorder"
            if order in archive.namelist() and archive.read(order).strip() != b"little":
                raise WeightsError(f"{path}: a big-endian weights file is not read")
            payload = _Unpickler(archive.read(pkl[0]), archive, prefix, limit).load()
    except WeightsError:
        raise
    except (OSError, zipfile.BadZipFile, pickle.UnpicklingError, KeyError, ValueError, EOFError,
            TypeError, AttributeError, IndexError) as err:
        raise WeightsError(f"{path}: not a readable caelo-graph weights file ({err})") from err
    if not isinstance(payload, dict) or not isinstance(payload.get("state_dict"), dict):
        raise WeightsError(f"{path}: not a caelo-graph weights file (no state_dict)")
    return payload


def _payload_of(path: Path, arch: str) -> dict[str, Any]:
    """:func:`read_torch_weights` of a file that must hold ``arch`` weights."""
    payload = read_torch_weights(path)
    if payload.get("arch") != arch:
        raise WeightsError(f"{path}: holds '{payload.get('arch')}' weights, expected '{arch}'")
    return payload


def _arrays(path: Path, payload: dict[str, Any], shapes: dict[str, tuple[int, ...] | None]) -> dict[str, np.ndarray]:
    """The float32 arrays ``shapes`` names (a None shape: any), with the architecture check's error."""
    sd = payload["state_dict"]
    if set(sd) != set(shapes):
        raise WeightsError(f"{path}: does not fit the {payload.get('arch')} architecture "
                           f"(keys {sorted(set(sd) ^ set(shapes))})")
    out = {}
    for key, shape in shapes.items():
        a = np.asarray(sd[key])
        if shape is not None and a.shape != shape:
            raise WeightsError(f"{path}: does not fit the {payload.get('arch')} architecture "
                               f"({key} is {a.shape}, expected {shape})")
        out[key] = np.ascontiguousarray(a, dtype=np.float32)
    return out


class ResponseLayer:
    """Table 1 layers 1-2 (Conv 3x3 / 32, 'same', ReLU; Conv 1x1 / 8, ReLU): the 2D CAE's response
    (eq. 3) as :meth:`CAE2D.response_channels_last` computes it, in numpy.

    Layer 1 is one matrix product of the (32, 28) kernel (27 taps and the bias) with the (28, H W)
    taps of every pixel (im2col, zero padding, a row of ones); layer 2 one product of those
    (H W, 33) activations (and ones) with the (33, 8) kernel; both through numpy's BLAS (one thread
    in the odometry's front-end workers), ~8 ms for a 64 x 1792 crop.
    """

    def __init__(self, w1: np.ndarray, b1: np.ndarray, w2: np.ndarray, b2: np.ndarray) -> None:
        c1, c0 = w1.shape[:2]
        # im2col rows: tap (dy, dx) major, input channel minor (as _columns), then the bias.
        taps = np.asarray(w1, dtype=np.float32).transpose(0, 2, 3, 1).reshape(c1, 9 * c0)
        self.w1 = np.ascontiguousarray(np.concatenate([taps, np.asarray(b1, np.float32)[:, None]], 1))
        w2 = np.asarray(w2, dtype=np.float32).reshape(w2.shape[0], -1)  # (8, 32)
        self.w2 = np.ascontiguousarray(np.concatenate([w2.T, np.asarray(b2, np.float32)[None]], 0))
        self._local = threading.local()

    @classmethod
    def from_file(cls, path: str | Path) -> ResponseLayer:
        path = Path(path)
        payload = _payload_of(path, "cae2d")
        shapes: dict[str, tuple[int, ...] | None] = {
            f"conv{i}.{k}": None for i in range(1, 7) for k in ("weight", "bias")}
        shapes.update({"conv1.weight": (32, 3, 3, 3), "conv1.bias": (32,), "conv2.weight": (8, 32, 1, 1),
                       "conv2.bias": (8,)})
        a = _arrays(path, payload, shapes)
        return cls(a["conv1.weight"], a["conv1.bias"], a["conv2.weight"], a["conv2.bias"])

    def _buffers(self, c: int, h: int, w: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """This thread's padded image (C, H+2, W+2), taps (9 C + 1, H, W) and layer-1 output
        (33, H W), kept between calls: ~30 MB that a fresh allocation would fault in each scan."""
        local = self._local.__dict__
        if local.get("shape") != (c, h, w):
            pad = np.zeros((c, h + 2, w + 2), dtype=np.float32)
            cols = np.empty((9 * c + 1, h, w), dtype=np.float32)
            cols[-1] = 1.0
            hidden = np.empty((self.w1.shape[0] + 1, h * w), dtype=np.float32)
            hidden[-1] = 1.0
            local.update(shape=(c, h, w), bufs=(pad, cols, hidden))
        return local["bufs"]

    def response_channels_last(self, x: np.ndarray) -> np.ndarray:
        """(B, 3, H, W) float32 -> (B, H, W, 8) float32, C-contiguous.

        Layer 1's input: the 3 x 3 taps of each channel (zero-padded by one pixel), tap major,
        and a row of ones (the bias)."""
        b, c, h, w = x.shape
        c1, c2 = self.w1.shape[0], self.w2.shape[1]
        out = np.empty((b, h, w, c2), dtype=np.float32)
        pad, cols, hidden = self._buffers(c, h, w)
        for i in range(b):
            pad[:, 1:-1, 1:-1] = x[i]
            for dy in range(3):
                for dx in range(3):
                    t = 3 * dy + dx
                    cols[t * c : (t + 1) * c] = pad[:, dy : dy + h, dx : dx + w]
            np.matmul(self.w1, cols.reshape(9 * c + 1, h * w), out=hidden[:c1])
            np.maximum(hidden[:c1], 0, out=hidden[:c1])
            r = out[i].reshape(h * w, c2)
            np.matmul(hidden.T, self.w2, out=r)
            np.maximum(r, 0, out=r)
        return out


class DistilledCodes:
    """The distilled 3D encoder (:mod:`caelo_graph.models.distilled`) in numpy: layer 1 as the sum
    of its weight rows over a patch's occupied cells (the kernels' ``embedding_sum``, or scipy's
    sparse product for a run's first scan: the same bits), layers 2-3 as two matrix products."""

    activation = "relu"

    def __init__(self, cells: np.ndarray, bias: np.ndarray, w1: np.ndarray, b1: np.ndarray,
                 w2: np.ndarray, b2: np.ndarray) -> None:
        self.cells = np.ascontiguousarray(cells, dtype=np.float32)  # (4096, H)
        self.bias = np.asarray(bias, dtype=np.float32)
        self.w1, self.b1 = np.ascontiguousarray(w1.T, dtype=np.float32), np.asarray(b1, dtype=np.float32)
        self.w2, self.b2 = np.ascontiguousarray(w2.T, dtype=np.float32), np.asarray(b2, dtype=np.float32)
        self.hidden = self.cells.shape[1]

    @classmethod
    def from_file(cls, path: str | Path) -> DistilledCodes:
        path = Path(path)
        payload = _payload_of(path, "distil3d")
        cells = np.asarray(payload["state_dict"].get("cells.weight", np.zeros((0, 0))))
        h = cells.shape[1] if cells.ndim == 2 else 0
        a = _arrays(path, payload, {"cells.weight": (CELLS, h), "bias": (h,), "fc1.weight": (h, h),
                                    "fc1.bias": (h,), "fc2.weight": (CODE_DIM, h), "fc2.bias": (CODE_DIM,)})
        return cls(a["cells.weight"], a["bias"], a["fc1.weight"], a["fc1.bias"], a["fc2.weight"], a["fc2.bias"])

    def layer1(self, flat: np.ndarray, starts: np.ndarray, kernels: ModuleType | None = None) -> np.ndarray:
        """(K, H) float32: each patch's summed weight rows (its cells ``flat[starts[k]:starts[k+1]]``),
        added in cell order: the kernel, or a sparse product (scipy's CSR, the same bits)."""
        if kernels is not None:
            return kernels.embedding_sum(self.cells, flat, starts)
        import scipy.sparse as sps

        K = len(starts) - 1
        occupancy = sps.csr_matrix((np.ones(len(flat), np.float32), flat, starts), shape=(K, CELLS))
        return np.asarray(occupancy @ self.cells, dtype=np.float32)  # the rows summed in order

    def codes(self, flat: np.ndarray, starts: np.ndarray, batch_size: int = 1024,
              kernels: ModuleType | None = None) -> np.ndarray:
        """(K, 20) float32 codes of K patches given as occupied cells (``flat`` (M,) cell indices
        ``x * 256 + y * 16 + z`` grouped by patch, ``starts`` (K + 1,)), ``batch_size`` at a time."""
        flat = np.ascontiguousarray(flat, dtype=np.int64)
        starts = np.ascontiguousarray(starts, dtype=np.int64)
        K = len(starts) - 1
        out = np.empty((K, CODE_DIM), dtype=np.float32)
        for a in range(0, K, batch_size):
            e = min(a + batch_size, K)
            h = self.layer1(flat[starts[a] : starts[e]], starts[a : e + 1] - starts[a], kernels)
            h += self.bias
            np.maximum(h, 0, out=h)
            h = h @ self.w1
            h += self.b1
            np.maximum(h, 0, out=h)
            np.matmul(h, self.w2, out=out[a:e])
            out[a:e] += self.b2
        return out


def _resolved(name_or_path: str | Path) -> Path:
    from caelo_graph.models.weights_files import check_weights_size, resolve_weights

    path = resolve_weights(name_or_path)
    if not path.is_file():
        raise WeightsError(f"{path}: weights file not found")
    check_weights_size(path)
    return path


def load_response_layer(name_or_path: str | Path = "cae2d.pt") -> ResponseLayer:
    """The 2D CAE's response layer from a ``cae2d`` weights file (a shipped name or a path)."""
    return ResponseLayer.from_file(_resolved(name_or_path))


def load_distilled_codes(name_or_path: str | Path = "cae3d_distilled.pt") -> DistilledCodes:
    """The distilled 3D encoder from a ``distil3d`` weights file (a shipped name or a path)."""
    return DistilledCodes.from_file(_resolved(name_or_path))


def weights_arch(name_or_path: str | Path) -> str | None:
    """The ``arch`` a weights file declares, or None where it cannot be read without torch."""
    try:
        return read_torch_weights(_resolved(name_or_path)).get("arch")
    except WeightsError:
        return None
