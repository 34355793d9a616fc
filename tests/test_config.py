"""Config: defaults, YAML and --set overrides, unknown keys, the shipped default.yaml is what
dump-config prints, the checks load_config makes on every value (options, integers, finite floats,
the range and order rules beside each field, device, the file itself), and the one config of
every command (--config, --sensor, --set)."""

from __future__ import annotations

import argparse
import dataclasses
import re
import subprocess
import sys
import typing
from pathlib import Path

import numpy as np
import pytest
import yaml

from caelo_graph import cli
from caelo_graph.commands.common import config_from_args
from caelo_graph.commands.dump_config import DEFAULT_YAML_HEADER, default_yaml
from caelo_graph.config import (
    DescriptionConfig,
    Ordered,
    PipelineConfig,
    Range,
    check_device,
    check_positive_float,
    check_positive_int,
    config_to_dict,
    dump_config,
    explicit_vertical_correction,
    load_config,
    split_hint,
    validate_config,
)
from caelo_graph.errors import ConfigError

DEFAULT_YAML = Path(__file__).resolve().parents[1] / "caelo_graph" / "configs" / "default.yaml"


def test_default_yaml_is_what_dump_config_prints(capsys: pytest.CaptureFixture[str]) -> None:
    """A default changed in the code and not regenerated into default.yaml fails here."""
    assert cli.main(["dump-config"]) == 0
    printed = capsys.readouterr().out
    assert DEFAULT_YAML.read_text() == DEFAULT_YAML_HEADER + printed == default_yaml(), (
        "regenerate: python -m caelo_graph.commands.dump_config > caelo_graph/configs/default.yaml")
    assert yaml.safe_load(DEFAULT_YAML.read_text()) == config_to_dict(PipelineConfig())


def test_overrides_and_round_trip(tmp_path: Path) -> None:
    f = tmp_path / "c.yaml"
    f.write_text("matching:\n  seed: 7\n  mutual: true\n")
    cfg = load_config(f, ["registration.decay=0.8", "description.voxel_sizes_m=[0.1, 0.2, 0.4]"])
    assert cfg.matching.seed == 7 and cfg.matching.mutual is True
    assert cfg.registration.decay == 0.8 and cfg.description.voxel_sizes_m == (0.1, 0.2, 0.4)
    dump_config(cfg, tmp_path / "out.yaml")
    assert load_config(tmp_path / "out.yaml") == cfg


@pytest.mark.parametrize("item", ["matching.nope=1", "nope.x=1", "matching.seed=abc", "matching"])
def test_bad_overrides(item: str) -> None:
    with pytest.raises(ConfigError):
        load_config(None, [item])


def test_missing_or_bad_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "none.yaml")
    (tmp_path / "bad.yaml").write_text("a: [1,\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_config(tmp_path / "bad.yaml")


# --- Validation at load: Literal options, integers, finite floats, ranges, device, files ---


def _annotations(rules: bool = False) -> dict[str, typing.Any]:
    """``{"section.key": annotation}`` of every field, read independently of the config's walker:
    the plain type (``int``), or with ``rules`` the full ``Annotated[int, Range(...)]``."""
    out: dict[str, typing.Any] = {}
    for sec in dataclasses.fields(PipelineConfig):
        hints = typing.get_type_hints(
            type(getattr(PipelineConfig(), sec.name)), include_extras=rules
        )
        out.update({f"{sec.name}.{name}": hint for name, hint in hints.items()})
    return out


_LEAVES = _annotations()
LITERAL_KEYS = sorted(k for k, h in _LEAVES.items() if typing.get_origin(h) is typing.Literal)
FLOAT_KEYS = sorted(k for k, h in _LEAVES.items() if h is float)
INT_KEYS = sorted(k for k, h in _LEAVES.items() if h is int)


def _value(cfg: PipelineConfig, key: str) -> object:
    section, name = key.split(".")
    return getattr(getattr(cfg, section), name)


def test_default_config_passes_validation() -> None:
    assert validate_config(PipelineConfig()) == PipelineConfig()
    assert load_config() == PipelineConfig()
    assert load_config(DEFAULT_YAML) == PipelineConfig()


def _ranged() -> list[tuple[str, typing.Any, Range]]:
    """``(key, int or float, its Range)`` of every number field with a range rule."""
    out = []
    for key, hint in _annotations(rules=True).items():
        base, rules = split_hint(hint)
        out += [(key, base, r) for r in rules if isinstance(r, Range)]
    return out


def test_every_rule_sits_on_a_field_it_can_check() -> None:
    """A range on a field that is no number, or an order naming no sibling of the same type,
    would silently check nothing."""
    hints = _annotations(rules=True)
    ranged = orders = 0
    for key, hint in hints.items():
        base, rules = split_hint(hint)
        for rule in rules:
            if isinstance(rule, Range):
                assert base in (int, float), key
                ranged += 1
            elif isinstance(rule, Ordered):
                other = key.split(".")[0] + "." + rule.other
                assert other in _LEAVES and _LEAVES[other] is _LEAVES[key], key
                orders += 1
            else:
                raise AssertionError(f"{key}: unknown rule {rule!r}")
    items = typing.get_args(_LEAVES["description.voxel_sizes_m"])  # a rule on each item's type
    assert all(isinstance(split_hint(h)[1][0], Range) for h in typing.get_args(hints["description.voxel_sizes_m"]))
    assert items == (float, float, float)
    # At least the ranges and orders of today (the walker sees the rules inside Annotated types).
    assert ranged >= 68 and orders >= 6 and LITERAL_KEYS and FLOAT_KEYS and INT_KEYS


def _outside(rule: Range, base: type) -> list[float]:
    """The nearest values of type ``base`` just outside ``rule``."""
    step = 1 if base is int else 0.5
    out = [rule.lo if rule.lo_open else rule.lo - step]
    if rule.hi is not None:
        out.append(rule.hi if rule.hi_open else rule.hi + step)
    return [base(v) for v in out]


@pytest.mark.parametrize("key, base, rule", _ranged(), ids=[k for k, _, _ in _ranged()])
def test_every_range_rule_is_enforced(key: str, base: type, rule: Range) -> None:
    """The validator reads each field's own rule: the values just outside it are refused."""
    for value in _outside(rule, base):
        with pytest.raises(ConfigError, match=f"^config {re.escape(key)}: {re.escape(repr(value))} must be "
                           f"{re.escape(str(rule))}$"):
            load_config(None, [f"{key}={value}"])


@pytest.mark.parametrize("key", LITERAL_KEYS)
def test_literal_fields_accept_only_their_options(key: str) -> None:
    options = typing.get_args(_LEAVES[key])
    for option in options:
        assert _value(load_config(None, [f"{key}={option}"]), key) == option
    with pytest.raises(
        ConfigError, match=f"config {key}: 'foo' is not one of {', '.join(options)}$"
    ):
        load_config(None, [f"{key}=foo"])


def test_bad_literal_message_and_yaml_file(tmp_path: Path) -> None:
    with pytest.raises(
        ConfigError, match=r"^config backend\.kind: 'foo' is not one of backward, graph, none$"
    ):
        load_config(None, ["backend.kind=foo"])
    f = tmp_path / "c.yaml"
    f.write_text("registration:\n  metric: Plane\n")
    with pytest.raises(
        ConfigError, match=r"config registration\.metric: 'Plane' is not one of plane, point"
    ):
        load_config(f)
    with pytest.raises(ConfigError, match="description.dtype: 'half'"):
        bad = DescriptionConfig(dtype="half")  # type: ignore[arg-type]
        validate_config(PipelineConfig(description=bad))


def test_bad_literal_stops_the_command_before_it_runs(tmp_path: Path) -> None:
    """`odom` on the bundled sample: a bad option is a one-line error and no run folder."""
    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "caelo_graph.cli",
            "odom",
            "--set",
            "registration.metric=foo",
            "--out",
            str(tmp_path / "out"),
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert res.returncode == 2 and "Traceback" not in res.stderr, res.stderr
    assert "registration.metric: 'foo' is not one of plane, point" in res.stderr
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(
    "raw, want", [("3", 3), ("3.0", 3), ("'3'", 3), ("' 3 '", 3), ("1e3", 1000), ("-0.0", 0)]
)
def test_integer_fields_accept_integral_values(raw: str, want: int) -> None:
    cfg = load_config(None, [f"matching.seed={raw}"])
    assert cfg.matching.seed == want and type(cfg.matching.seed) is int


@pytest.mark.parametrize(
    "raw, words",
    [
        ("1.7", "1.7 is not an integer"),
        ("true", "True is not an integer"),
        ("'1.5'", "'1.5' is not an integer"),
        (".inf", "inf is not an integer"),
        (".nan", "nan is not an integer"),
        ("[1]", r"\[1\] is not an integer"),
        ("abc", "cannot read 'abc' as int"),
    ],
)
def test_integer_fields_refuse_other_values(raw: str, words: str) -> None:
    with pytest.raises(ConfigError, match=f"^config matching.seed: {words}$"):
        load_config(None, [f"matching.seed={raw}"])


@pytest.mark.parametrize("key", INT_KEYS)
def test_every_integer_field_refuses_a_fraction(key: str) -> None:
    with pytest.raises(ConfigError, match=f"config {key}: 2.5 is not an integer"):
        load_config(None, [f"{key}=2.5"])


def test_integer_file_values(tmp_path: Path) -> None:
    f = tmp_path / "c.yaml"
    f.write_text("matching:\n  seed: '4'\n  max_iterations: 500.0\n")
    cfg = load_config(f)
    assert cfg.matching.seed == 4 and cfg.matching.max_iterations == 500
    f.write_text("matching:\n  seed: 4.5\n")
    with pytest.raises(ConfigError, match="matching.seed: 4.5 is not an integer"):
        load_config(f)


@pytest.mark.parametrize(
    "raw, want", [("true", True), ("off", False), ("'yes'", True), ("0", False)]
)
def test_boolean_fields_as_before(raw: str, want: bool) -> None:
    assert load_config(None, [f"matching.mutual={raw}"]).matching.mutual is want


def test_boolean_field_refuses_a_word() -> None:
    with pytest.raises(ConfigError, match="matching.mutual: cannot read 'maybe' as bool"):
        load_config(None, ["matching.mutual=maybe"])


@pytest.mark.parametrize("key", FLOAT_KEYS)
@pytest.mark.parametrize("raw", [".nan", ".inf", "-.inf", "nan", "'inf'"])
def test_every_float_field_refuses_nan_and_inf(key: str, raw: str) -> None:
    with pytest.raises(ConfigError, match=f"^config {key}: -?(nan|inf) is not a finite number$"):
        load_config(None, [f"{key}={raw}"])


@pytest.mark.parametrize(
    "raw, words",
    [
        ("[0.1, .nan, 0.4]", r"voxel_sizes_m\[1\]: nan is not a finite number"),
        ("[0.1, 0, 0.4]", r"voxel_sizes_m\[1\]: 0.0 must be > 0"),
        ("[0.1, 0.2]", r"voxel_sizes_m: \[0.1, 0.2\] must have 3 values"),
        ("0.1", "voxel_sizes_m: 0.1 is not a list"),
        ("[0.1, true, 0.4]", r"voxel_sizes_m\[1\]: True is not a number"),
    ],
)
def test_voxel_sizes_are_three_positive_finite_floats(raw: str, words: str) -> None:
    with pytest.raises(ConfigError, match=words):
        load_config(None, [f"description.voxel_sizes_m={raw}"])


def test_float_field_refuses_a_boolean() -> None:
    with pytest.raises(ConfigError, match="matching.confidence: True is not a number"):
        load_config(None, ["matching.confidence=true"])


@pytest.mark.parametrize(
    "item, words",
    [
        ("projection.rows=0", r"projection.rows: 0 must be in \(0, 1024\]"),
        ("projection.cols=-1", r"projection.cols: -1 must be in \(0, 16384\]"),
        ("projection.cols=10000000", r"projection.cols: 10000000 must be in \(0, 16384\]"),
        ("projection.beams=1", "projection.beams: 1 must be >= 2"),
        ("projection.crop_cols=0", "projection.crop_cols: 0 must be > 0"),
        ("detection.window_half=0", "detection.window_half: 0 must be >= 1"),
        ("detection.border=-1", "detection.border: -1 must be >= 0"),
        ("detection.max_keypoints=0", r"detection.max_keypoints: 0 must be in \(0, 100000\]"),
        ("detection.min_range_m=-1", r"detection.min_range_m: -1.0 must be >= 0"),
        ("description.patch_size=0", r"description.patch_size: 0 must be in \(0, 64\]"),
        ("description.batch_size=0", r"description.batch_size: 0 must be in \(0, 65536\]"),
        ("description.max_voxels=-1", "description.max_voxels: -1 must be >= 0"),
        ("matching.inlier_threshold_m=0", r"matching.inlier_threshold_m: 0.0 must be > 0"),
        ("matching.min_iterations=0", "matching.min_iterations: 0 must be >= 1"),
        ("matching.confidence=0", r"matching.confidence: 0.0 must be in \(0, 1\)"),
        ("matching.confidence=1", r"matching.confidence: 1.0 must be in \(0, 1\)"),
        ("matching.min_inliers=2", "matching.min_inliers: 2 must be >= 3"),
        ("matching.refine_scale_m=-0.1", "matching.refine_scale_m: -0.1 must be >= 0"),
        ("matching.seed=-1", "matching.seed: -1 must be >= 0"),
        ("keyframes.min_gap=0", "keyframes.min_gap: 0 must be >= 1"),
        ("registration.initial_threshold_m=0", "registration.initial_threshold_m: 0.0 must be > 0"),
        ("registration.decay=0", r"registration.decay: 0.0 must be in \(0, 1\]"),
        ("registration.decay=1.01", r"registration.decay: 1.01 must be in \(0, 1\]"),
        ("registration.min_threshold_m=-0.1", "registration.min_threshold_m: -0.1 must be >= 0"),
        ("registration.max_iterations=0", r"registration.max_iterations: 0 must be in \[1, 10000\]"),
        ("registration.max_iterations=1000000000", r"registration.max_iterations: 1000000000 must be in \[1, 10000\]"),
        ("matching.max_iterations=1000000001", r"matching.max_iterations: 1000000001 must be in \[1, 1000000\]"),
        ("loops.sectors=36001", r"loops.sectors: 36001 must be in \[4, 3600\]"),
        ("registration.ground_voxel_m=0", "registration.ground_voxel_m: 0.0 must be > 0"),
        ("registration.max_correction_m=0", "registration.max_correction_m: 0.0 must be > 0"),
        ("backend.robust_k=0", "backend.robust_k: 0.0 must be > 0"),
        ("model.frame_workers=-1", r"model.frame_workers: -1 must be in \[0, 256\]"),
        ("model.threads=-2", r"model.threads: -2 must be in \[0, 4096\]"),
        ("synthetic.frames=0", "synthetic.frames: 0 must be >= 1"),
        ("synthetic.range_noise_m=-0.01", "synthetic.range_noise_m: -0.01 must be >= 0"),
    ],
)
def test_out_of_range_values_are_refused(item: str, words: str) -> None:
    with pytest.raises(ConfigError, match=f"^config {words}$"):
        load_config(None, [item])


@pytest.mark.parametrize(
    "items",
    [
        ["description.max_voxels=0", "matching.refine_scale_m=0", "registration.min_threshold_m=0"],
        ["registration.decay=1", "matching.confidence=0.5", "matching.min_inliers=3"],
        ["model.frame_workers=0", "model.threads=0", "synthetic.frames=1", "detection.border=0"],
        [
            "matching.min_iterations=7",
            "matching.max_iterations=7",
            "keyframes.min_gap=5",
            "keyframes.max_gap=5",
        ],
        ["projection.rows=64", "projection.crop_rows=64", "projection.crop_cols=1800"],
        ["projection.rows=1024", "projection.cols=16384", "registration.max_iterations=10000",
         "matching.max_iterations=1000000", "detection.max_keypoints=100000", "model.threads=4096"],
    ],
)
def test_edge_values_are_accepted(items: list[str]) -> None:
    cfg = load_config(None, items)
    for item in items:
        key, raw = item.split("=")
        assert _value(cfg, key) == yaml.safe_load(raw)


@pytest.mark.parametrize(
    "items, words",
    [
        (
            ["matching.min_iterations=200", "matching.max_iterations=100"],
            r"matching.min_iterations: 200 must be <= matching.max_iterations \(100\)",
        ),
        (
            ["keyframes.min_gap=4", "keyframes.max_gap=3"],
            r"keyframes.min_gap: 4 must be <= keyframes.max_gap \(3\)",
        ),
        (["projection.beams=70"], r"projection.beams: 70 must be <= projection.rows \(69\)"),
        (
            ["projection.crop_cols=1801"],
            r"projection.crop_cols: 1801 must be <= projection.cols \(1800\)",
        ),
        (
            ["projection.fov_up_deg=-24.8"],
            r"projection.fov_down_deg: -24.8 must be < projection.fov_up_deg \(-24.8\)",
        ),
    ],
)
def test_ordered_pairs(items: list[str], words: str) -> None:
    with pytest.raises(ConfigError, match=f"^config {words}$"):
        load_config(None, items)


def test_ordering_is_checked_on_the_final_values(tmp_path: Path) -> None:
    """A file lowering max_iterations and --set lowering min_iterations: fine together."""
    f = tmp_path / "c.yaml"
    f.write_text("matching:\n  max_iterations: 50\n")
    assert load_config(f, ["matching.min_iterations=10"]).matching.max_iterations == 50
    with pytest.raises(ConfigError, match="min_iterations: 100 must be <="):
        load_config(f)


# --- model.device and the helpers the train command reuses ---


def _fake_cuda(monkeypatch: pytest.MonkeyPatch, count: int) -> None:
    import torch

    monkeypatch.setattr(torch.cuda, "is_available", lambda: count > 0)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: count)


@pytest.mark.parametrize(
    "device", ["foo", "CUDA", "gpu", "cuda:", "cuda:x", "cuda0", " cpu", "", "mps"]
)
def test_bad_device_names(device: str) -> None:
    with pytest.raises(ConfigError, match=r"is not a device \(use cpu, cuda, cuda:N or auto\)$"):
        check_device(device, "--device")
    with pytest.raises(ConfigError, match=f"^config model.device: '{device}' is not a device"):
        load_config(None, [f"model.device='{device}'"])


def test_cuda_without_cuda_is_refused(monkeypatch: pytest.MonkeyPatch) -> None:
    import torch

    _fake_cuda(monkeypatch, 0)
    version = re.escape(torch.__version__)
    for device in ("cuda", "cuda:0", "cuda:1"):
        with pytest.raises(
            ConfigError,
            match=rf"^config model.device: '{device}' requested but torch {version} "
            r"has no CUDA device \(use cpu or auto\)$",
        ):
            load_config(None, [f"model.device={device}"])
    assert check_device("auto", "--device") == "cpu"
    assert load_config(None, ["model.device=auto"]).model.device == "cpu"


def test_cuda_devices_with_cuda(monkeypatch: pytest.MonkeyPatch) -> None:
    _fake_cuda(monkeypatch, 2)
    assert load_config(None, ["model.device=auto"]).model.device == "cuda"
    assert [check_device(d, "--device") for d in ("cuda", "cuda:0", "cuda:1", "cpu")] == [
        "cuda",
        "cuda:0",
        "cuda:1",
        "cpu",
    ]
    with pytest.raises(
        ConfigError, match=r"--device: 'cuda:2' requested but torch sees 2 CUDA device\(s\)"
    ):
        check_device("cuda:2", "--device")


def test_auto_is_resolved_in_the_dumped_config(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    _fake_cuda(monkeypatch, 0)
    dump_config(load_config(None, ["model.device=auto"]), tmp_path / "out.yaml")
    assert yaml.safe_load((tmp_path / "out.yaml").read_text())["model"]["device"] == "cpu"


def test_cpu_config_does_not_import_torch() -> None:
    code = (
        "import sys; from caelo_graph.config import load_config, check_device; "
        "load_config(None, ['model.device=cpu']); check_device('cpu', 'x'); "
        "print('torch' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


@pytest.mark.parametrize(
    "value, want", [(3, 3), ("3", 3), (3.0, 3), (np.int64(5), 5), ("1e2", 100)]
)
def test_check_positive_int_accepts(value: object, want: int) -> None:
    got = check_positive_int(value, "--batch-size")
    assert got == want and type(got) is int


@pytest.mark.parametrize(
    "value, words",
    [
        (0, "0 must be > 0"),
        (-4, "-4 must be > 0"),
        (1.5, "1.5 is not an integer"),
        (True, "True is not an integer"),
        ("x", "cannot read 'x' as int"),
        (None, "None is not an integer"),
    ],
)
def test_check_positive_int_refuses(value: object, words: str) -> None:
    with pytest.raises(ConfigError, match=f"^--batch-size: {words}$"):
        check_positive_int(value, "--batch-size")


@pytest.mark.parametrize(
    "value, want", [(1e-3, 1e-3), ("0.01", 0.01), (2, 2.0), (np.float32(0.5), 0.5)]
)
def test_check_positive_float_accepts(value: object, want: float) -> None:
    got = check_positive_float(value, "--lr")
    assert got == want and type(got) is float


@pytest.mark.parametrize(
    "value, words",
    [
        (0.0, "0.0 must be > 0"),
        (-1e-3, "-0.001 must be > 0"),
        (float("nan"), "nan is not a finite number"),
        (float("inf"), "inf is not a finite number"),
        (True, "True is not a number"),
        ("fast", "cannot read 'fast' as float"),
    ],
)
def test_check_positive_float_refuses(value: object, words: str) -> None:
    with pytest.raises(ConfigError, match=f"^--lr: {words}$"):
        check_positive_float(value, "--lr")


# --- the YAML file and --set syntax ---


def test_utf8_file_with_bom(tmp_path: Path) -> None:
    f = tmp_path / "c.yaml"
    f.write_bytes(b"\xef\xbb\xbfmatching:\n  seed: 7\ndata:\n  kitti_root: /d\xc3\xa9j\xc3\xa0\n")
    cfg = load_config(f)
    assert cfg.matching.seed == 7 and cfg.data.kitti_root == "/déjà"


@pytest.mark.parametrize(
    "raw, byte, offset",
    [
        (b"matching:\n  seed: \xff\n", 0xFF, 18),
        (b"\xef\xbb\xbfdata:\n  kitti_root: /d\xe9j\xe0\n", 0xE9, 25),  # Latin-1 after a BOM
        ("matching: {seed: 1}".encode("utf-16"), 0xFF, 0),
    ],
)
def test_non_utf8_file_is_one_line_error(
    tmp_path: Path, raw: bytes, byte: int, offset: int
) -> None:
    f = tmp_path / "c.yaml"
    f.write_bytes(raw)
    assert raw[offset] == byte
    with pytest.raises(
        ConfigError,
        match=rf"^{re.escape(str(f))}: not UTF-8 text \(byte 0x{byte:02x} at offset {offset}\)$",
    ):
        load_config(f)


def test_directory_as_config_is_one_line_error(tmp_path: Path) -> None:
    with pytest.raises(
        ConfigError, match=rf"^{re.escape(str(tmp_path))}: is a directory, not a config file$"
    ):
        load_config(tmp_path)


@pytest.mark.parametrize("text", ["", "# only a comment\n"])
def test_empty_file_gives_the_defaults(tmp_path: Path, text: str) -> None:
    (tmp_path / "c.yaml").write_text(text)
    assert load_config(tmp_path / "c.yaml") == PipelineConfig()


def test_yaml_nested_too_deeply_is_one_line(tmp_path: Path) -> None:
    """100,000 nested lists or mappings (file or --set): one line, no RecursionError."""
    f = tmp_path / "deep.yaml"
    for text in ("matching: " + "[" * 100_000 + "]" * 100_000 + "\n", "a:\n" + "".join(
            " " * k + "b:\n" for k in range(1, 3_000)) + "c: 1\n", "x: " + "{a: " * 100_000 + "1" + "}" * 100_000):
        f.write_text(text)
        with pytest.raises(ConfigError) as err:
            load_config(f)
        assert "\n" not in str(err.value) and str(f) in str(err.value)
    with pytest.raises(ConfigError, match=r"--set matching.seed: .* is not a YAML value \(nested too deeply\)"):
        load_config(None, ["matching.seed=" + "[" * 100_000])


@pytest.mark.parametrize(
    "text, words",
    [
        ("- 1\n- 2\n", "top level must be a mapping"),
        ("matching: 3\n", "config section 'matching' must be a mapping"),
    ],
)
def test_file_shape_errors(tmp_path: Path, text: str, words: str) -> None:
    (tmp_path / "c.yaml").write_text(text)
    with pytest.raises(ConfigError, match=words):
        load_config(tmp_path / "c.yaml")


@pytest.mark.parametrize(
    "items, words",
    [
        (["matching.seed=[1,"], r"--set matching.seed: '\[1,' is not a YAML value"),
        (["matching=1", "matching.seed=2"], "'matching' was already given a value"),
        (["model.cae2d=[a, b]"], r"model.cae2d: \['a', 'b'\] is not a string"),
    ],
)
def test_bad_set_syntax(items: list[str], words: str) -> None:
    with pytest.raises(ConfigError, match=words):
        load_config(None, items)


@pytest.mark.parametrize(
    "items",
    [
        ["backend.kind=foo"],
        ["matching.seed=1.7"],
        ["matching.seed=[1,"],
        ["matching.confidence=.nan"],
        ["model.device=tpu"],
        ["matching.min_inliers=1"],
    ],
)
def test_messages_are_one_line(items: list[str]) -> None:
    with pytest.raises(ConfigError) as err:
        load_config(None, items)
    assert "\n" not in str(err.value)


def test_fast_config_changes_only_the_keypoint_count() -> None:
    fast = load_config(DEFAULT_YAML.parent / "fast.yaml")
    assert fast.detection.max_keypoints == 256
    assert config_to_dict(fast) | {"detection": {}} == config_to_dict(PipelineConfig()) | {"detection": {}}
    assert fast.detection == PipelineConfig().detection.__class__(max_keypoints=256)


@pytest.mark.parametrize(
    "item",
    [
        "registration.point_sigma_floor_m=0",
        "matching.point_sigma_floor_m=-0.1",
        "backend.relinearize_threshold=-1",
        "backend.prediction_sigma_rot_rad=0",
        "backend.prediction_sigma_trans_m=0",
        "projection.max_range_m=0",
    ],
)
def test_noise_floors_and_ranges_are_validated(item: str) -> None:
    with pytest.raises(ConfigError, match=item.split("=")[0]):
        load_config(overrides=[item])


# --- The one config of every command, and "did the user set it?" ---


def _args(sets: list[str] = (), config: str | None = None, sensor: str | None = None) -> argparse.Namespace:  # type: ignore[assignment]
    return argparse.Namespace(set=list(sets), config=config, sensor=sensor)


def test_config_from_args_applies_file_preset_defaults_sets_flags_in_order(tmp_path: Path) -> None:
    """--config < --sensor preset < a command's defaults (before) < --set < its flags (extra)."""
    f = tmp_path / "c.yaml"
    f.write_text("projection:\n  beams: 40\n  cols: 1900\nmatching:\n  seed: 1\n")
    assert config_from_args(_args(config=str(f))).projection.cols == 1900
    cfg = config_from_args(_args(config=str(f), sensor="VLP-16"))
    assert (cfg.projection.beams, cfg.projection.cols, cfg.matching.seed) == (16, 1800, 1)  # preset > file
    assert config_from_args(_args(config=str(f), sensor="VLP-16"), before=["projection.cols=2000"]).projection.cols == 2000
    cfg = config_from_args(_args(["projection.cols=2048"], str(f), "VLP-16"), before=["projection.cols=2000"])
    assert cfg.projection.cols == 2048  # --set beats the command's default and the preset
    assert config_from_args(_args(["projection.cols=2048"]), ["projection.cols=1900"]).projection.cols == 1900
    assert config_from_args(_args(), before=["matching.seed=4"]).matching.seed == 4


def test_explicit_vertical_correction(tmp_path: Path) -> None:
    """Set means named by --set (any value, the default too) or differing from the default; a
    copy of default.yaml names every key and must not turn KITTI's fix on for a bag."""

    def explicit(sets: list[str], config: str | None = None) -> float | None:
        return explicit_vertical_correction(config_from_args(_args(sets, config)), sets)

    assert explicit([]) is None
    assert explicit(["data.vertical_correction_deg=0.22"]) == 0.22  # named: kept, even at the default
    assert explicit([" data.vertical_correction_deg =0"]) == 0.0
    assert explicit(["matching.seed=3"]) is None
    assert explicit([], str(DEFAULT_YAML)) is None
    copy = tmp_path / "c.yaml"
    copy.write_text("data:\n  vertical_correction_deg: 0.1\n")
    assert explicit([], str(copy)) == 0.1
    assert explicit_vertical_correction(load_config(None, ["data.vertical_correction_deg=0.3"])) == 0.3
