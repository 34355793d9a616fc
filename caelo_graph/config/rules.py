"""The rules a config value must meet, written beside its field, and the one validator that reads them.

A field's rules ride in its ``Annotated`` type: ``rows: Annotated[int, Range(0, 1024, lo_open=True)]``
(a number range; for a tuple field, on each item's type) and ``Ordered("<=", "rows")`` (an order
against a sibling field). :func:`validate_config` walks every field: ``Literal`` options, integers,
finite floats, then those rules. Values from YAML or ``--set`` are converted to the field's type
first (:func:`coerce`).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import numbers
import re
from dataclasses import dataclass, fields, is_dataclass
from typing import TYPE_CHECKING, Annotated, Any, Literal, get_args, get_origin, get_type_hints

import yaml

from caelo_graph.errors import ConfigError

if TYPE_CHECKING:
    from caelo_graph.config.sections import PipelineConfig


@dataclass(frozen=True)
class Range:
    """Allowed numbers: ``lo`` up to ``hi`` (``None``: unbounded), each end open or closed."""

    lo: float
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False

    def __contains__(self, x: float) -> bool:
        if x < self.lo or (self.lo_open and x == self.lo):
            return False
        return self.hi is None or x < self.hi or (not self.hi_open and x == self.hi)

    def __str__(self) -> str:
        def text(x: float) -> str:  # 1000000, not 1e+06
            return str(int(x)) if float(x).is_integer() else f"{x:g}"

        if self.hi is None:
            return f"{'>' if self.lo_open else '>='} {text(self.lo)}"
        left, right = "(" if self.lo_open else "[", ")" if self.hi_open else "]"
        return f"in {left}{text(self.lo)}, {text(self.hi)}{right}"


@dataclass(frozen=True)
class Ordered:
    """This field ``op`` (``"<="`` or ``"<"``) the sibling field ``other`` of the same section."""

    op: Literal["<=", "<"]
    other: str

    def holds(self, a: float, b: float) -> bool:
        return a <= b if self.op == "<=" else a < b


POSITIVE = Range(0, lo_open=True)
NON_NEGATIVE = Range(0)
AT_LEAST_1 = Range(1)

#: The common shapes of a numeric field (every float must also be finite).
PositiveFloat = Annotated[float, POSITIVE]
NonNegativeFloat = Annotated[float, NON_NEGATIVE]
PositiveInt = Annotated[int, POSITIVE]
NonNegativeInt = Annotated[int, NON_NEGATIVE]
Count = Annotated[int, AT_LEAST_1]
Fraction = Annotated[float, Range(0, 1)]


def split_hint(hint: Any) -> tuple[Any, tuple[Any, ...]]:
    """``Annotated[T, *rules]`` -> ``(T, rules)``; any other hint -> ``(hint, ())``."""
    if get_origin(hint) is Annotated:
        base, *extras = get_args(hint)
        return base, tuple(extras)
    return hint, ()


def _range_of(rules: tuple[Any, ...]) -> Range | None:
    return next((r for r in rules if isinstance(r, Range)), None)


@functools.cache
def field_hints(cls: type) -> dict[str, Any]:
    """The resolved field annotations of a config dataclass, rules included (strings in the source)."""
    return get_type_hints(cls, include_extras=True)


# --- Converting a YAML / --set value to the field's type ---


def _to_bool(value: Any, where: str) -> bool:
    """true/false, 1/0, yes/no, on/off for a string; Python truth for anything else."""
    if isinstance(value, str):
        low = value.strip().lower()
        if low in ("true", "1", "yes", "on"):
            return True
        if low in ("false", "0", "no", "off"):
            return False
        raise ConfigError(f"{where}: cannot read {value!r} as bool")
    return bool(value)


def to_int(value: Any, where: str) -> int:
    """An integral value as int (``3``, ``"3"``, ``3.0``, ``"1e3"``); refuses ``1.7``, ``True``."""
    number = value
    if isinstance(value, str):
        try:
            return int(value.strip())
        except ValueError:
            try:
                number = float(value)
            except ValueError:
                raise ConfigError(f"{where}: cannot read {value!r} as int") from None
    if isinstance(number, numbers.Integral) and not isinstance(number, bool):
        return int(number)
    if isinstance(number, float) and number.is_integer():
        return int(number)
    raise ConfigError(f"{where}: {value!r} is not an integer")


def to_float(value: Any, where: str) -> float:
    """A number or numeric string as float (finiteness is checked by :func:`check_number`)."""
    if isinstance(value, bool) or not isinstance(value, (numbers.Real, str)):
        raise ConfigError(f"{where}: {value!r} is not a number")
    try:
        return float(value)
    except ValueError:
        raise ConfigError(f"{where}: cannot read {value!r} as float") from None


def first_line(err: Exception) -> str:
    return (str(err).splitlines() or [type(err).__name__])[0]


def yaml_value(raw: str, where: str) -> Any:
    """A ``--set`` value or a list written as a string, parsed as YAML."""
    try:
        return yaml.safe_load(raw)
    except yaml.YAMLError as err:
        raise ConfigError(f"{where}: {raw!r} is not a YAML value ({first_line(err)})") from err
    except RecursionError:
        raise ConfigError(f"{where}: {raw[:20]!r}... is not a YAML value (nested too deeply)") from None


def _item_hints(args: tuple[Any, ...], n: int) -> tuple[Any, ...]:
    """Item types of ``tuple[X, ...]`` (n times X) or ``tuple[X, Y, Z]`` (as given)."""
    return (args[0],) * n if args[1:] == (Ellipsis,) else args


def coerce(value: Any, hint: Any, where: str) -> Any:
    """Convert a YAML / --set value to the field's annotated type ``hint`` (rules are not checked here)."""
    hint, _ = split_hint(hint)
    if hint is bool:
        return _to_bool(value, where)
    if hint is int:
        return to_int(value, where)
    if hint is float:
        return to_float(value, where)
    if hint is str or get_origin(hint) is Literal:
        if isinstance(value, (dict, list)):
            raise ConfigError(f"{where}: {value!r} is not a string")
        if isinstance(value, bool) and {"on", "off"} <= set(get_args(hint)):
            return "on" if value else "off"  # YAML 1.1 reads a bare on / off as a boolean
        return str(value)
    if get_origin(hint) is tuple:
        if isinstance(value, str):
            value = yaml_value(value, where)
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: {value!r} is not a list")
        items = _item_hints(get_args(hint), len(value))
        if len(items) != len(value):
            raise ConfigError(f"{where}: {list(value)!r} must have {len(items)} values")
        return tuple(coerce(v, t, f"{where}[{i}]") for i, (v, t) in enumerate(zip(value, items)))
    return value


# --- Checking a value against its type and rules ---


def check_number(value: Any, rule: Range | None, where: str) -> None:
    """A finite real number within ``rule`` (if any); else a one-line :class:`ConfigError`."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ConfigError(f"{where}: {value!r} is not a number")
    if not math.isfinite(value):
        raise ConfigError(f"{where}: {value!r} is not a finite number")
    if rule is not None and value not in rule:
        raise ConfigError(f"{where}: {value!r} must be {rule}")


def check_value(value: Any, hint: Any, where: str) -> None:
    """One field: a ``Literal`` option, an integer, a finite float, within its ``Range`` if any."""
    hint, rules = split_hint(hint)
    rule = _range_of(rules)
    if get_origin(hint) is Literal:
        allowed = get_args(hint)
        if value not in allowed:
            raise ConfigError(f"{where}: {value!r} is not one of {', '.join(map(str, allowed))}")
    elif get_origin(hint) is tuple:
        for i, (v, t) in enumerate(zip(value, _item_hints(get_args(hint), len(value)))):
            check_value(v, t, f"{where}[{i}]")
    elif hint is int:
        if isinstance(value, bool) or not isinstance(value, numbers.Integral):
            raise ConfigError(f"{where}: {value!r} is not an integer")
        check_number(value, rule, where)
    elif hint is float:
        check_number(value, rule, where)


def _check_section(obj: Any, prefix: str, orders: list[tuple[str, Any, Ordered, str, Any]]) -> None:
    """Check every leaf under ``obj``; collect its :class:`Ordered` rules for after the values."""
    hints = field_hints(type(obj))
    for f in fields(obj):
        value = getattr(obj, f.name)
        if is_dataclass(value):
            _check_section(value, f"{prefix}{f.name}.", orders)
            continue
        check_value(value, hints[f.name], f"config {prefix}{f.name}")
        for rule in split_hint(hints[f.name])[1]:
            if isinstance(rule, Ordered):
                orders.append((f"{prefix}{f.name}", value, rule, f"{prefix}{rule.other}", getattr(obj, rule.other)))


def validate_config(cfg: PipelineConfig) -> PipelineConfig:
    """Check every value of ``cfg``; return it with ``model.device`` resolved (see check_device).

    ``Literal`` fields must hold one of their options, ints be ints, floats be finite, numbers lie
    in their field's ``Range`` and ``Ordered`` pairs be ordered (checked once every value passed).
    The first broken rule raises a one-line :class:`ConfigError` naming the key and the value.
    """
    orders: list[tuple[str, Any, Ordered, str, Any]] = []
    _check_section(cfg, "", orders)
    for a, va, rule, b, vb in orders:
        if not rule.holds(va, vb):
            raise ConfigError(f"config {a}: {va!r} must be {rule.op} {b} ({vb!r})")
    device = check_device(cfg.model.device, "config model.device")
    if device != cfg.model.device:
        cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, device=device))
    return cfg


# --- Values checked outside a config (model.device, command-line sizes) ---

_CUDA_DEVICE = re.compile(r"cuda(:[0-9]+)?")


def check_device(device: str, where: str) -> str:
    """Check a torch device name and resolve ``"auto"``; ``where`` (``--device``) prefixes errors.

    Accepts ``"cpu"``, ``"cuda"``, ``"cuda:N"`` and ``"auto"`` (``"cuda"`` when
    ``torch.cuda.is_available()``, else ``"cpu"``) and returns the concrete device. Anything
    else, or a CUDA device that torch cannot see, is a :class:`ConfigError`. torch is imported
    only for a device other than ``"cpu"``, so a CPU config stays light.
    """
    if device == "cpu":
        return device
    if not isinstance(device, str) or not (device == "auto" or _CUDA_DEVICE.fullmatch(device)):
        raise ConfigError(f"{where}: {device!r} is not a device (use cpu, cuda, cuda:N or auto)")
    import torch

    if not torch.cuda.is_available():
        if device == "auto":
            return "cpu"
        raise ConfigError(
            f"{where}: {device!r} requested but torch {torch.__version__} has no CUDA device "
            "(use cpu or auto)"
        )
    if device == "auto":
        return "cuda"
    index, count = int(device.partition(":")[2] or 0), torch.cuda.device_count()
    if index >= count:
        raise ConfigError(f"{where}: {device!r} requested but torch sees {count} CUDA device(s)")
    return device


def check_positive_int(value: Any, where: str) -> int:
    """``value`` as an int > 0 (``3``, ``"3"`` and ``3.0`` are fine); else a :class:`ConfigError`.

    For command-line sizes such as ``train --batch-size``; ``where`` names the option.
    """
    n = to_int(value, where)
    check_number(n, POSITIVE, where)
    return n


def check_positive_float(value: Any, where: str) -> float:
    """``value`` as a finite float > 0; else a :class:`ConfigError`.

    For command-line values such as ``train --lr``; ``where`` names the option.
    """
    x = to_float(value, where)
    check_number(x, POSITIVE, where)
    return x
