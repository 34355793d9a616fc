"""The CAE networks against the paper's Table 1 (2D CAE) and Table 2 (3D CAE), on CPU with random weights.

Each table is written out below as the paper gives it (op, kernel, channels, activation); the tests
derive the expected layer list, output shapes, parameter counts and a functional re-implementation
from that spec and compare the modules with it.
"""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from caelo_graph.errors import WeightsError
from caelo_graph.models.cae2d import CAE2D
from caelo_graph.models.cae3d import CAE3D, Encoder3D
from caelo_graph.models.loading import load_cae2d, load_cae3d, save_weights

# (op, kernel, out channels, activation) - Table 1, input 3 x 64 x 1792
TABLE1 = [
    ("conv", 3, 32, "relu"),
    ("conv", 1, 8, "relu"),
    ("pool", 2, None, None),
    ("conv", 3, 16, "relu"),
    ("pool", 2, None, None),
    ("conv", 3, 16, "relu"),
    ("up", 2, None, None),
    ("conv", 3, 8, "relu"),
    ("up", 2, None, None),
    ("conv", 1, 3, "linear"),
]
# Table 2 encoder, input 1 x 16^3 (the paper's activations)
TABLE2_ENCODER = [
    ("conv", 3, 8, "relu"),
    ("pool", 2, None, None),
    ("conv", 3, 16, "relu"),
    ("pool", 2, None, None),
    ("conv", 3, 32, "relu"),
    ("flatten", None, 2048, None),
    ("dense", None, 200, "relu"),
    ("dense", None, 20, "linear"),
]
# Table 2 decoder (mirror), sigmoid output trained with binary cross-entropy
TABLE2_DECODER = [
    ("dense", None, 200, "relu"),
    ("dense", None, 2048, "relu"),
    ("reshape", None, 32, None),
    ("conv", 3, 32, "relu"),
    ("up", 2, None, None),
    ("conv", 3, 16, "relu"),
    ("up", 2, None, None),
    ("conv", 3, 8, "relu"),
    ("conv", 3, 1, "sigmoid"),
]


def _expected_shapes(table, in_ch: int, spatial: tuple[int, ...]) -> list[tuple[int, ...]]:
    shapes, c, s, flat = [], in_ch, spatial, None
    for op, _k, out, _a in table:
        if op == "conv":
            c = out
        elif op == "pool":
            s = tuple(v // 2 for v in s)
        elif op == "up":
            s = tuple(v * 2 for v in s)
        elif op == "flatten":
            flat = c * math.prod(s)
            assert flat == out
        elif op == "dense":
            flat = out
        elif op == "reshape":
            c, s, flat = out, (4, 4, 4), None
        shapes.append((flat,) if flat is not None and op in ("flatten", "dense") else (c, *s))
    return shapes


def _expected_params(table, in_ch: int, ndim: int) -> list[int]:
    params, c = [], in_ch
    for op, k, out, _a in table:
        if op == "conv":
            params.append(c * out * k**ndim + out)
            c = out
        elif op == "dense":
            params.append(c * out + out)
            c = out
        elif op in ("flatten", "reshape"):
            c = out
    return params


def _trace(model: nn.Module, x: torch.Tensor, fn=None) -> list[tuple[str, nn.Module, tuple[int, ...]]]:
    """Every leaf-module call in execution order: (kind, module, output shape without batch)."""
    calls = []

    def hook(mod, _inp, out):
        kind = {nn.Conv2d: "conv", nn.Conv3d: "conv", nn.MaxPool2d: "pool", nn.MaxPool3d: "pool",
                nn.Upsample: "up", nn.Linear: "dense"}[type(mod)]
        calls.append((kind, mod, tuple(out.shape[1:])))

    handles = [m.register_forward_hook(hook) for m in model.modules() if len(list(m.children())) == 0]
    try:
        with torch.no_grad():
            (fn or model)(x)
    finally:
        for h in handles:
            h.remove()
    return calls


def _act(name, x):
    return {"relu": F.relu, "tanh": torch.tanh, "linear": lambda v: v, "sigmoid": torch.sigmoid}[name](x)


def _functional(table, calls, x, act_override=None):
    """Re-run the table with the traced modules' parameters through torch.nn.functional."""
    mods = iter(m for kind, m, _ in calls if kind in ("conv", "dense"))
    for op, k, out, act in table:
        if op == "conv":
            m = next(mods)
            conv = F.conv2d if x.dim() == 4 else F.conv3d
            x = _act(act_override(act) if act_override else act, conv(x, m.weight, m.bias, padding=k // 2))
        elif op == "dense":
            m = next(mods)
            x = _act(act_override(act) if act_override else act, F.linear(x, m.weight, m.bias))
        elif op == "pool":
            x = (F.max_pool2d if x.dim() == 4 else F.max_pool3d)(x, 2)
        elif op == "up":
            x = F.interpolate(x, scale_factor=2, mode="nearest")
        elif op == "flatten":
            x = x.flatten(1)
        elif op == "reshape":
            x = x.view(-1, out, 4, 4, 4)
    return x


# ---------------------------------------------------------------- Table 1


def test_cae2d_matches_table1():
    torch.manual_seed(0)
    model = CAE2D().eval()
    x = torch.randn(1, 3, 64, 1792)
    calls = _trace(model, x)
    assert [c[0] for c in calls] == [row[0] for row in TABLE1]
    assert [c[2] for c in calls] == _expected_shapes(TABLE1, 3, (64, 1792))
    convs = [c[1] for c in calls if c[0] == "conv"]
    spec = [row for row in TABLE1 if row[0] == "conv"]
    for m, (_, k, out, _) in zip(convs, spec):
        assert m.kernel_size == (k, k) and m.out_channels == out and m.stride == (1, 1)
        assert m.padding == (k // 2, k // 2)  # 'same'
    for m in (c[1] for c in calls if c[0] in ("pool", "up")):
        if isinstance(m, nn.Upsample):
            assert m.mode == "nearest" and m.scale_factor == 2
        else:
            assert m.kernel_size == 2 and m.stride == 2
    assert [sum(p.numel() for p in m.parameters()) for m in convs] == _expected_params(TABLE1, 3, 2)
    assert sum(p.numel() for p in model.parameters()) == sum(_expected_params(TABLE1, 3, 2))
    # activations: the module computes exactly the table's composition
    xs = torch.randn(2, 3, 64, 128)
    with torch.no_grad():
        np_ref = _functional(TABLE1, _trace(model, xs), xs)
        torch.testing.assert_close(model(xs), np_ref, rtol=0, atol=0)
        # the response layer is layers 1-2 (8 channels, ReLU), decode is the rest
        r = model.response(xs)
        torch.testing.assert_close(r, _functional(TABLE1[:2], _trace(model, xs)[:2], xs), rtol=0, atol=0)
        assert r.shape == (2, 8, 64, 128) and (r >= 0).all()
        torch.testing.assert_close(model.decode(r), model(xs), rtol=0, atol=0)
        # the inference layout (channels-last conv, 1x1 conv as a matmul) gives the same values
        torch.testing.assert_close(
            model.response_channels_last(xs), r.permute(0, 2, 3, 1), rtol=1e-5, atol=1e-5
        )
        assert (model(xs) < 0).any()  # linear output layer


# ---------------------------------------------------------------- Table 2


@pytest.mark.parametrize("activation", ["relu", "tanh"])
def test_cae3d_matches_table2(activation):
    torch.manual_seed(0)
    model = CAE3D(activation=activation).eval()
    x = (torch.rand(3, 1, 16, 16, 16) < 0.05).float()
    enc_calls = _trace(model.encoder, x)
    assert [c[0] for c in enc_calls] == [r[0] for r in TABLE2_ENCODER if r[0] != "flatten"]
    expected = [s for r, s in zip(TABLE2_ENCODER, _expected_shapes(TABLE2_ENCODER, 1, (16, 16, 16)))
                if r[0] != "flatten"]
    assert [c[2] for c in enc_calls] == expected
    code = model.encode(x)
    dec_calls = _trace(model.decoder, code, model.decoder.logits)
    assert [c[0] for c in dec_calls] == [r[0] for r in TABLE2_DECODER if r[0] != "reshape"]
    expected = [s for r, s in zip(TABLE2_DECODER, _expected_shapes(TABLE2_DECODER, 20, ()))
                if r[0] != "reshape"]
    assert [c[2] for c in dec_calls] == expected
    for kind, m, _ in enc_calls + dec_calls:
        if kind == "conv":
            assert m.kernel_size == (3, 3, 3) and m.padding == (1, 1, 1) and m.stride == (1, 1, 1)
        if kind == "pool":
            assert m.kernel_size == 2 and m.stride == 2
        if kind == "up":
            assert m.mode == "nearest" and m.scale_factor == 2
    enc_p = [sum(p.numel() for p in m.parameters()) for k, m, _ in enc_calls if k in ("conv", "dense")]
    dec_p = [sum(p.numel() for p in m.parameters()) for k, m, _ in dec_calls if k in ("conv", "dense")]
    assert enc_p == _expected_params(TABLE2_ENCODER, 1, 3)
    assert dec_p == _expected_params(TABLE2_DECODER, 20, 3)
    assert sum(p.numel() for p in model.parameters()) == sum(enc_p) + sum(dec_p)

    # activations: the paper's (relu, linear code) or the authors' release (tanh everywhere)
    override = None if activation == "relu" else (lambda a: "tanh" if a in ("relu", "linear") else a)
    with torch.no_grad():
        torch.testing.assert_close(code, _functional(TABLE2_ENCODER, enc_calls, x, override), rtol=0, atol=0)
        logits = model(x)
        probs = _functional(TABLE2_DECODER, dec_calls, code)
        torch.testing.assert_close(torch.sigmoid(logits), probs, rtol=1e-6, atol=1e-7)
        torch.testing.assert_close(model.decoder(code), probs, rtol=1e-6, atol=1e-7)
        # head(h1) takes layer 1's pre-activation output
        torch.testing.assert_close(model.encoder.head(model.encoder.conv1(x)), code, rtol=0, atol=0)
    assert code.shape == (3, 20) and logits.shape == (3, 1, 16, 16, 16)
    if activation == "tanh":
        assert code.abs().max() < 1
    else:
        bigger = CAE3D("relu").eval()
        with torch.no_grad():
            codes = bigger.encode((torch.rand(64, 1, 16, 16, 16) < 0.3).float())
        assert (codes < 0).any()  # linear code layer


# ---------------------------------------------------------------- shapes, dtypes, weights files


def test_encode_decode_shapes_and_dtypes():
    torch.manual_seed(1)
    m2, m3 = CAE2D().eval(), CAE3D().eval()
    with torch.no_grad():
        x2 = torch.randn(2, 3, 64, 256)
        assert m2(x2).dtype == torch.float32 and m2(x2).shape == x2.shape
        assert m2.response(x2).shape == (2, 8, 64, 256)
        x3 = (torch.rand(5, 1, 16, 16, 16) < 0.05).float()
        code = m3.encode(x3)
        assert code.shape == (5, 20) and code.dtype == torch.float32
        assert m3.decoder(code).shape == (5, 1, 16, 16, 16)
        p = m3.decoder(code)
        assert ((p > 0) & (p < 1)).all()
        assert m2.double()(x2.double()).dtype == torch.float64
        assert Encoder3D("tanh").double()(x3.double()).dtype == torch.float64


def test_state_dict_round_trip(tmp_path: Path):
    torch.manual_seed(2)
    m2, m3 = CAE2D(), CAE3D(activation="tanh")
    p2 = save_weights(m2, tmp_path / "a.pt", "cae2d", meta={"epochs": 1})
    p3 = save_weights(m3, tmp_path / "b.pt", "cae3d")
    l2, l3 = load_cae2d(p2), load_cae3d(p3)
    assert l3.encoder.activation == "tanh" and not l2.training
    for a, b in ((m2, l2), (m3, l3)):
        sa, sb = a.state_dict(), b.state_dict()
        assert sa.keys() == sb.keys()
        for k in sa:
            torch.testing.assert_close(sa[k], sb[k], rtol=0, atol=0)
    x = (torch.rand(2, 1, 16, 16, 16) < 0.1).float()
    with torch.no_grad():
        torch.testing.assert_close(l3.encode(x), m3.eval().encode(x), rtol=0, atol=0)


def test_wrong_weights_file_is_a_one_line_error(tmp_path: Path):
    p2 = save_weights(CAE2D(), tmp_path / "cae2d_file.pt", "cae2d")
    with pytest.raises(WeightsError) as err:
        load_cae3d(p2)
    assert "cae2d_file.pt" in str(err.value) and "\n" not in str(err.value)
    # right label, wrong shapes
    bad = save_weights(CAE3D(), tmp_path / "mislabelled.pt", "cae2d")
    with pytest.raises(WeightsError) as err:
        load_cae2d(bad)
    assert "mislabelled.pt" in str(err.value) and "\n" not in str(err.value)
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a torch file")
    with pytest.raises(WeightsError, match="junk.pt"):
        load_cae2d(junk)
    with pytest.raises(WeightsError, match="missing.pt"):
        load_cae3d(tmp_path / "missing.pt")


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_models_on_gpu_match_cpu():
    torch.manual_seed(3)
    m2, m3 = CAE2D().eval(), CAE3D().eval()
    x2 = torch.randn(1, 3, 64, 256)
    x3 = (torch.rand(4, 1, 16, 16, 16) < 0.05).float()
    with torch.no_grad():
        ref2, ref3 = m2(x2), m3.encode(x3)
        got2 = m2.to("cuda")(x2.to("cuda")).cpu()
        got3 = m3.to("cuda").encode(x3.to("cuda")).cpu()
    torch.testing.assert_close(got2, ref2, rtol=1e-3, atol=1e-3)
    torch.testing.assert_close(got3, ref3, rtol=1e-3, atol=1e-3)


_HASH_SCRIPT = r"""
import json, resource, sys
from caelo_graph.errors import WeightsError
from caelo_graph.models.loading import weights_record

vm = next(int(l.split()[1]) * 1024 for l in open("/proc/self/status") if l.startswith("VmSize:"))
resource.setrlimit(resource.RLIMIT_AS, (vm + (3 << 30), resource.RLIM_INFINITY))  # a safety net only
base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
out = {}
for path in sys.argv[1:]:
    try:
        out[path] = weights_record(path)["sha256"]
    except WeightsError as err:
        out[path] = "WeightsError: " + str(err)
    except BaseException as err:
        out[path] = type(err).__name__
out["grown_kb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - base
print(json.dumps(out))
"""


@pytest.mark.slow
def test_weights_are_hashed_in_a_stream_and_huge_files_refused(tmp_path: Path):
    """A 512 MiB weights file is hashed without holding it (peak growth < 300 MB, the SHA-256 of
    its bytes); a 6 GiB one (``model.cae2d=`` a wrong file) is refused before it is hashed or
    loaded, in one line. Both files are sparse: no disk is used."""
    import hashlib
    import json
    import subprocess
    import sys

    mid, huge = tmp_path / "mid.pt", tmp_path / "huge.pt"
    for path, size in ((mid, 512 << 20), (huge, 6 << 30)):
        with path.open("wb") as f:
            f.truncate(size)
    for load in (load_cae2d, load_cae3d):
        with pytest.raises(WeightsError, match=r"huge\.pt: 6\.0 GiB is no CAE weights file \(at most 1 GiB"):
            load(huge)
    run = subprocess.run([sys.executable, "-c", _HASH_SCRIPT, str(mid), str(huge)], capture_output=True,
                         text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-2000:]
    out = json.loads(run.stdout.strip().splitlines()[-1])
    zeros = hashlib.sha256()
    for _ in range(512):
        zeros.update(bytes(1 << 20))
    assert out[str(mid)] == zeros.hexdigest()
    assert out[str(huge)].startswith(f"WeightsError: {huge}: 6.0 GiB is no CAE weights file"), out
    assert out["grown_kb"] < 300_000, out
