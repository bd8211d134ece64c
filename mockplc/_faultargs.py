"""Fault arguments: a kind's spec by name, and its arguments checked against the table."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

from mockplc._faulttable import FAULT_SPECS
from mockplc._faulttypes import FaultError, FaultParam, FaultSpec, FaultValue, ParamType

SPECS_BY_KIND: dict[str, FaultSpec] = {spec.kind.value: spec for spec in FAULT_SPECS}


def fault_spec(kind: str) -> FaultSpec:
    """The spec of a fault kind, or FaultError naming the known kinds."""
    try:
        return SPECS_BY_KIND[kind]
    except KeyError:
        known = ", ".join(SPECS_BY_KIND)
        raise FaultError(f"unknown fault kind {kind!r} (known: {known})") from None


def _parse_value(spec: FaultSpec, param: FaultParam, raw: object) -> FaultValue:
    where = f"{spec.kind.value}: {param.name}"
    value: FaultValue
    if param.value_type is ParamType.CHOICE:
        if not isinstance(raw, str):
            raise FaultError(f"{where} must be a string")
        value = raw.lower()
    elif isinstance(raw, bool):
        article = "an" if param.value_type is ParamType.INT else "a"
        raise FaultError(f"{where} must be {article} {param.value_type.value}, got {raw!r}")
    elif param.value_type is ParamType.INT:
        if isinstance(raw, int):
            value = raw
        elif isinstance(raw, str):
            try:
                value = int(raw, 0)
            except ValueError:
                raise FaultError(f"{where} must be an integer, got {raw!r}") from None
        else:
            raise FaultError(f"{where} must be an integer, got {raw!r}")
    else:
        if isinstance(raw, int | float):
            value = float(raw)
        elif isinstance(raw, str):
            try:
                value = float(raw)
            except ValueError:
                raise FaultError(f"{where} must be a number, got {raw!r}") from None
        else:
            raise FaultError(f"{where} must be a number, got {raw!r}")
    if param.choices and value not in param.choices:
        allowed = ", ".join(str(c) for c in param.choices)
        raise FaultError(f"{where} must be one of {allowed}, got {raw!r}")
    if isinstance(value, int | float) and not (
        (param.minimum is None or value >= param.minimum)
        and (param.maximum is None or value <= param.maximum)
    ):
        raise FaultError(f"{where} must be in {param.minimum:g}..{param.maximum:g}, got {raw!r}")
    return value


def parse_fault_args(
    kind: str, args: Mapping[str, object]
) -> tuple[FaultSpec, dict[str, FaultValue]]:
    """Validate named arguments for a kind, filling in the fixed defaults."""
    spec = fault_spec(kind)
    known = {param.name for param in spec.params}
    unknown = sorted(set(args) - known)
    if unknown:
        expected = ", ".join(sorted(known)) or "no arguments"
        raise FaultError(f"{kind}: unknown argument {unknown[0]!r} (takes {expected})")
    parsed: dict[str, FaultValue] = {}
    for param in spec.params:
        if param.name in args:
            parsed[param.name] = _parse_value(spec, param, args[param.name])
        elif param.required:
            raise FaultError(f"{kind}: missing argument {param.name} (usage: {spec.usage()})")
        elif param.default is not None:
            parsed[param.name] = param.default
    return spec, parsed


def args_from_words(kind: str, words: Sequence[str]) -> dict[str, FaultValue]:
    """Turn command-line words (`200`, `door 20`, `code=6`) into validated named arguments."""
    spec = fault_spec(kind)
    named: dict[str, object] = {}
    positional = [word for word in words if "=" not in word]
    for word in words:
        if "=" in word:
            name, _, value = word.partition("=")
            named[name.replace("-", "_")] = value
    if len(positional) > len(spec.params):
        raise FaultError(f"{kind}: too many arguments (usage: {spec.usage()})")
    for param, word in zip(spec.params, positional, strict=False):
        if param.name in named:
            raise FaultError(f"{kind}: {param.name} given twice")
        named[param.name] = word
    return parse_fault_args(kind, named)[1]
