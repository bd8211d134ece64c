"""Markdown tables rendered from the data tables, so docs/mockplc.md cannot drift from the code."""

from __future__ import annotations

import canopen
from canopen.objectdictionary import ODVariable

from mockplc._cell import PROGRAMS
from mockplc._drives import DRIVES, EDS_PATH
from mockplc._faulttable import FAULT_SPECS
from mockplc._faulttypes import FaultParam, ParamType
from mockplc._opcua import NAMESPACE_URI, OBJECT_NAME, OPCUA_VARIABLES
from mockplc._registers import REGISTER_MAP


def _cell(text: str) -> str:
    return text.replace("|", "\\|")


def _address(first: int, words: int) -> str:
    return str(first) if words == 1 else f"{first}-{first + words - 1}"


def render_register_table() -> str:
    """The register map as a markdown table."""
    lines = [
        "| addr | name | access | type | meaning |",
        "|---|---|---|---|---|",
    ]
    for point in REGISTER_MAP:
        access = "read/write" if point.writable else "read"
        lines.append(
            f"| {_address(point.address, point.words)} | {point.name} | {access} "
            f"| {point.value_type} | {_cell(point.doc)} |"
        )
    return "\n".join(lines) + "\n"


def render_opcua_table() -> str:
    """The OPC UA address space (Objects/MockPLC) as a markdown table."""
    lines = [
        f"Namespace `{NAMESPACE_URI}`; every node id is `ns=<index>;s=<name>` under "
        f"`Objects/{OBJECT_NAME}`.\n",
        "| variable | registers | type | access | meaning |",
        "|---|---|---|---|---|",
    ]
    for variable in OPCUA_VARIABLES:
        access = "read/write" if variable.writable else "read"
        lines.append(
            f"| {variable.name} | {_address(variable.first_register, variable.words)} "
            f"| {variable.type_name} | {access} | {_cell(variable.doc)} |"
        )
    return "\n".join(lines) + "\n"


def render_program_table() -> str:
    """The simulated programs as a markdown table."""
    lines = [
        "| program | name | cycle time | parts per cycle | reject rate | what it does |",
        "|---|---|---|---|---|---|",
    ]
    for program in PROGRAMS:
        lines.append(
            f"| {program.number} | {program.name} | {program.cycle_time_ms} ms "
            f"| {program.parts_per_cycle} | {program.reject_rate:.0%} | {_cell(program.doc)} |"
        )
    return "\n".join(lines) + "\n"


def _param_doc(param: FaultParam) -> str:
    if param.choices:
        allowed = ", ".join(str(choice) for choice in param.choices)
        text = f"`{param.name}`: {param.doc}, one of {allowed}"
    elif param.value_type is ParamType.CHOICE:
        text = f"`{param.name}`: {param.doc}"
    else:
        text = f"`{param.name}`: {param.doc}, {param.minimum:g}..{param.maximum:g}"
    if param.default_doc:
        return text + f" (default: {param.default_doc})"
    return text + ("" if param.default is None else f" (default {param.default})")


def render_fault_table() -> str:
    """Every fault kind, its arguments and what a client sees, as a markdown table."""
    lines = [
        "| inject | arguments | what it does | what a client sees | clear |",
        "|---|---|---|---|---|",
    ]
    for spec in FAULT_SPECS:
        params = "; ".join(_param_doc(param) for param in spec.params) or "none"
        clear = "momentary, nothing to clear" if spec.momentary else f"`clear {spec.kind.value}`"
        lines.append(
            f"| `{_cell(spec.usage())}` | {_cell(params)} | {_cell(spec.doc)} "
            f"| {_cell(spec.client_sees)} | {clear} |"
        )
    return "\n".join(lines) + "\n"


def render_drive_table() -> str:
    """The simulated drives and their COB-IDs as a markdown table."""
    lines = [
        "| drive | node | 0x1008 name | what it is | boot-up / heartbeat | TPDO1 | RPDO1 | "
        "SDO rx / tx | EMCY |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for spec in DRIVES:
        n = spec.node_id
        lines.append(
            f"| {spec.name} | {n} | {spec.device_name} | {_cell(spec.doc)} | 0x{0x700 + n:03X} "
            f"| 0x{0x180 + n:03X} | 0x{0x200 + n:03X} | 0x{0x600 + n:03X} / 0x{0x580 + n:03X} "
            f"| 0x{0x80 + n:03X} |"
        )
    return "\n".join(lines) + "\n"


def _od_default(variable: ODVariable) -> str:
    value = variable.default
    if isinstance(value, str):
        return f"`{value}`"
    if value is None:
        return ""
    if variable.relative:
        return f"$NODEID+0x{value - DRIVES[0].node_id:X}"
    return f"0x{value:X}" if value > 0xFFFF else str(value)


def render_object_table() -> str:
    """The drives' object dictionary (mockplc/eds/sim-drive-402.eds) as a markdown table."""
    od = canopen.import_od(str(EDS_PATH), DRIVES[0].node_id)
    lines = [
        "| index | sub | name | access | default | PDO |",
        "|---|---|---|---|---|---|",
    ]
    for index in od:
        entry = od[index]
        members = [entry] if isinstance(entry, ODVariable) else [entry[s] for s in entry]
        for variable in members:
            sub = "" if isinstance(entry, ODVariable) else str(variable.subindex)
            name = variable.name if sub == "" else f"{entry.name}: {variable.name}"
            lines.append(
                f"| 0x{index:04X} | {sub} | {_cell(name)} | {variable.access_type} "
                f"| {_od_default(variable)} | {'yes' if variable.pdo_mappable else ''} |"
            )
    return "\n".join(lines) + "\n"


def render_reference() -> str:
    """All generated tables, as `python -m mockplc docs` prints them."""
    return "\n".join(
        [
            "## Register map\n",
            render_register_table(),
            "## OPC UA address space\n",
            render_opcua_table(),
            "## Programs\n",
            render_program_table(),
            "## Fault kinds\n",
            render_fault_table(),
            "## CANopen drives\n",
            render_drive_table(),
            "## Drive object dictionary\n",
            render_object_table(),
        ]
    )
