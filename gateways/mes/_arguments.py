"""The Call checks asyncua leaves to the server (notes §4.2): input arguments against the method.

Every method the MES server binds is called through `check_arguments` first, against the
InputArguments its node declares (`_expected_inputs`): too few, too many or ill-typed arguments
get the Call service's own answer (Annex B.1), and the handler never runs.
"""

from __future__ import annotations

from dataclasses import dataclass

from asyncua import Node, ua


@dataclass(frozen=True, slots=True)
class _Expected:
    """One input argument as the method node declares it."""

    name: str
    data_type: ua.NodeId
    value_rank: int
    structure: type | None


async def _expected_inputs(method: Node) -> list[_Expected]:
    try:
        arguments = await (await method.get_child("0:InputArguments")).read_value()
    except ua.UaError:
        return []
    return [
        _Expected(a.Name, a.DataType, a.ValueRank, ua.extension_objects_by_datatype.get(a.DataType))
        for a in arguments
    ]


def check_arguments(
    inputs: tuple[ua.Variant, ...], expected: list[_Expected]
) -> ua.CallMethodResult | None:
    """The Call service's answer to wrong arguments (Annex B.1), or None when they fit."""
    if len(inputs) < len(expected):
        return ua.CallMethodResult(StatusCode=ua.StatusCode(ua.StatusCodes.BadArgumentsMissing))
    if len(inputs) > len(expected):
        return ua.CallMethodResult(StatusCode=ua.StatusCode(ua.StatusCodes.BadTooManyArguments))
    results: list[ua.StatusCode] = []
    for variant, want in zip(inputs, expected, strict=True):
        results.append(ua.StatusCode() if _fits(variant, want) else _mismatch())
    if any(not r.is_good() for r in results):
        return ua.CallMethodResult(
            StatusCode=ua.StatusCode(ua.StatusCodes.BadInvalidArgument),
            InputArgumentResults=results,
        )
    return None


def _mismatch() -> ua.StatusCode:
    return ua.StatusCode(ua.StatusCodes.BadTypeMismatch)


def _fits(variant: ua.Variant, want: _Expected) -> bool:
    value = variant.Value
    if want.value_rank >= 1:
        if value is not None and not isinstance(value, list):
            return False
        values = value or []
    else:
        if isinstance(value, list) or (value is None and want.structure is not None):
            return False
        values = [value]
    if want.structure is not None:
        return all(isinstance(v, want.structure) for v in values)
    if want.data_type.NamespaceIndex == 0:
        if variant.VariantType == ua.VariantType.Null and want.value_rank >= 1:
            return True  # a null array is an empty array
        return bool(variant.VariantType == ua.datatype_to_varianttype(want.data_type))
    return True
