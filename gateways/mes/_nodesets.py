"""The OPC UA companion NodeSets the MES server is built on, read from the checkout and imported.

`make setup` fetches them from the pinned npm package `node-opcua-nodesets` into share/nodesets
(DESIGN §9); they are not in git. Two fixes are made to the XML text in memory before asyncua
imports it (notes/opcua-asyncua.md): nodes marked `DesignToolOnly="true"` are dropped (nine in DI
1.05; left in they fail with BadParentNodeIdInvalid), and `<Definition IsOptionSet="true">`
option-set definitions are removed, so the type imports as a plain integer alias (asyncua issue
1869, the Machinery Jobs OutputInfoType on Byte).
"""

from __future__ import annotations

import logging
import os
import re
from dataclasses import dataclass
from pathlib import Path

from asyncua import Server

from cell import ServiceStartError

# In dependency order: Machinery 1.04 needs DI and IA; Machinery Jobs needs ISA-95 Job Control.
NODESET_FILES = (
    "Opc.Ua.Di.NodeSet2.xml",
    "Opc.Ua.IA.NodeSet2.xml",
    "Opc.Ua.Machinery.NodeSet2.xml",
    "opc.ua.isa95-jobcontrol.nodeset2.xml",
    "Opc.Ua.Machinery.Jobs.Nodeset2.xml",
)
DI_URI = "http://opcfoundation.org/UA/DI/"
MACHINERY_URI = "http://opcfoundation.org/UA/Machinery/"
ISA95_URI = "http://opcfoundation.org/UA/ISA95-JOBCONTROL_V2/"
JOBS_URI = "http://opcfoundation.org/UA/Machinery/Jobs/"

# The checkout's folder, where `make setup` puts the files; CELL_NODESETS_DIR overrides it.
# Absolute, not resolved: the service may reach its code only through descriptor links.
DEFAULT_DIR = Path(os.path.abspath(__file__)).parents[2] / "share" / "nodesets"

_DESIGN_TOOL_ONLY = re.compile(
    r'<UA(?P<kind>\w+)\s[^>]*DesignToolOnly="true"[^>]*>.*?</UA(?P=kind)>\s*', flags=re.S
)
_OPTIONSET_DEFINITION = re.compile(
    r'<Definition\s[^>]*IsOptionSet="true"[^>]*>.*?</Definition>\s*', flags=re.S
)


class NodeSetsMissing(ServiceStartError):
    """The NodeSet files are not where the service looks; the message says what to run."""


@dataclass(frozen=True, slots=True)
class PatchedNodeSet:
    """One NodeSet's XML after the two fixes, and how much each fix removed."""

    name: str
    xml: str
    design_tool_only_dropped: int
    option_sets_dropped: int


def nodeset_dir() -> Path:
    """Where the NodeSets are read from."""
    override = os.environ.get("CELL_NODESETS_DIR")
    return Path(override) if override else DEFAULT_DIR


def missing_files(folder: Path) -> list[str]:
    """The NodeSet files that `folder` lacks."""
    return [name for name in NODESET_FILES if not (folder / name).is_file()]


def patch(name: str, xml: str) -> PatchedNodeSet:
    """Apply the two in-memory fixes to one NodeSet's text."""
    without_design, design = _DESIGN_TOOL_ONLY.subn("", xml)
    without_sets, option_sets = _OPTIONSET_DEFINITION.subn("", without_design)
    return PatchedNodeSet(name, without_sets, design, option_sets)


def read_patched(folder: Path) -> list[PatchedNodeSet]:
    """All five NodeSets, patched, in import order; NodeSetsMissing names the fix."""
    missing = missing_files(folder)
    if missing:
        raise NodeSetsMissing(
            f"the OPC UA NodeSets are missing from {folder} ({', '.join(missing)}): "
            "run `make setup` (it fetches them from the npm package node-opcua-nodesets)"
        )
    return [patch(name, (folder / name).read_text(encoding="utf-8")) for name in NODESET_FILES]


async def import_nodesets(server: Server, folder: Path) -> list[PatchedNodeSet]:
    """Import the five NodeSets into an initialised server (about a second)."""
    patched = read_patched(folder)
    # The importer warns about every parent reference the NodeSets state twice ("overwriting
    # parent target"), dozens of lines a start that say nothing about this cell.
    importer_log = logging.getLogger("asyncua.common.xmlimporter")
    level = importer_log.level
    importer_log.setLevel(logging.ERROR)
    try:
        for nodeset in patched:
            await server.import_xml(xmlstring=nodeset.xml)
    finally:
        importer_log.setLevel(level)
    return patched
