"""The finite state machines of the address space as a generic client reads them (OPC 10000-16).

MachineryItemState, MachineryOperationMode and JobOrderControl are FiniteStateMachineType
instances. asyncua's `instantiate` leaves every variable of theirs Null, so a client browsing
them read nothing. `FiniteStateMachine` binds one instance to its type's states and transitions
(read once from the type: StateNumber, TransitionNumber, FromState and ToState) and writes:

- `CurrentState` (the state's name), its `Id` (the type's state node) and its `Number` (added
  here: ISA95StateDataType's StateNumber is defined as this Number);
- `LastTransition` and its `Id` on every change, where the instance has it (the Machinery ones);
  before the first change it reads Bad_WaitingForInitialData;
- `AvailableStates` and `AvailableTransitions`, once, where the instance has them (added to
  JobOrderControl, whose state machine is only the job orders' metadata, OPC 10031-4 §6.2.1.1);
- when the machine has no state (JobOrderControl with no job order), CurrentState, its Id and
  Number and LastTransition have the status Bad_StateNotActive (OPC 10000-16 §4.4.2).

Nothing is written when the state is unchanged, so a subscribed client sees each change once.
"""

from __future__ import annotations

from dataclasses import dataclass

from asyncua import Node, ua

_STATE_TYPES = frozenset({ua.ObjectIds.StateType, ua.ObjectIds.InitialStateType})
_NOT_ACTIVE = ua.StatusCode(ua.StatusCodes.BadStateNotActive)
_NO_TRANSITION_YET = ua.StatusCode(ua.StatusCodes.BadWaitingForInitialData)


@dataclass(frozen=True, slots=True)
class _State:
    """One state of the type: its node and StateNumber."""

    node_id: ua.NodeId
    number: int


@dataclass(frozen=True, slots=True)
class _Transition:
    """One transition of the type: its name, node and TransitionNumber."""

    name: str
    node_id: ua.NodeId
    number: int


@dataclass(frozen=True, slots=True)
class _Variables:
    """The instance's state machine variables (None where the instance has not got one)."""

    current: Node
    current_id: Node
    current_number: Node
    last_transition: Node | None
    last_transition_id: Node | None


class FiniteStateMachine:
    """One FiniteStateMachineType instance, written by state name (module docstring)."""

    def __init__(
        self,
        variables: _Variables,
        states: dict[str, _State],
        transitions: dict[tuple[str, str], _Transition],
    ) -> None:
        self._variables = variables
        self._states = states
        self._transitions = transitions
        self._current: str | None = None
        self._shown = False  # something (a state or "not active") has been written

    @classmethod
    async def bind(
        cls, machine: Node, machine_type: Node, *, metadata: bool = False
    ) -> FiniteStateMachine:
        """Bind `machine` to its type's states; with `metadata`, add AvailableStates and
        AvailableTransitions where the instance lacks them. Nothing is shown yet."""
        states, transitions = await _read_type(machine_type)
        current = await machine.get_child("0:CurrentState")
        variables = _Variables(
            current=current,
            current_id=await current.get_child("0:Id"),
            current_number=await _child_or_property(current, "Number", ua.VariantType.UInt32),
            last_transition=await _child(machine, "0:LastTransition"),
            last_transition_id=await _child(machine, "0:LastTransition", "0:Id"),
        )
        if variables.last_transition is not None:
            await variables.last_transition.write_value(ua.DataValue(StatusCode=_NO_TRANSITION_YET))
        if variables.last_transition_id is not None:
            await variables.last_transition_id.write_value(
                ua.DataValue(StatusCode=_NO_TRANSITION_YET)
            )
        await _write_available(
            machine, "AvailableStates", [s.node_id for s in states.values()], add=metadata
        )
        await _write_available(
            machine,
            "AvailableTransitions",
            [t.node_id for t in transitions.values()],
            add=metadata,
        )
        return cls(variables, states, transitions)

    @property
    def current(self) -> str | None:
        """The state shown now; None before the first and while not active."""
        return self._current

    def state_names(self) -> list[str]:
        """The type's states, by name."""
        return list(self._states)

    async def show(self, state_name: str) -> None:
        """Make `state_name` (one of the type's states) the current state."""
        state = self._states.get(state_name)
        if state is None:
            raise ValueError(f"{state_name!r} is not a state of this machine: {self.state_names()}")
        if self._shown and self._current == state_name:
            return
        variables = self._variables
        before = self._current
        await variables.current.write_value(ua.LocalizedText(state_name))
        await variables.current_id.write_value(ua.Variant(state.node_id, ua.VariantType.NodeId))
        await variables.current_number.write_value(ua.Variant(state.number, ua.VariantType.UInt32))
        transition = self._transitions.get((before, state_name)) if before is not None else None
        if transition is not None:
            if variables.last_transition is not None:
                await variables.last_transition.write_value(ua.LocalizedText(transition.name))
            if variables.last_transition_id is not None:
                await variables.last_transition_id.write_value(
                    ua.Variant(transition.node_id, ua.VariantType.NodeId)
                )
        self._current, self._shown = state_name, True

    async def show_not_active(self) -> None:
        """The machine has no state now: its variables read Bad_StateNotActive."""
        if self._shown and self._current is None:
            return
        variables = self._variables
        for node in (
            variables.current,
            variables.current_id,
            variables.current_number,
            variables.last_transition,
            variables.last_transition_id,
        ):
            if node is not None:
                await node.write_value(ua.DataValue(StatusCode=_NOT_ACTIVE))
        self._current, self._shown = None, True


async def _read_type(
    machine_type: Node,
) -> tuple[dict[str, _State], dict[tuple[str, str], _Transition]]:
    """The type's states (by name) and transitions (by the names of their ends)."""
    states: dict[str, _State] = {}
    names: dict[ua.NodeId, str] = {}
    transition_nodes: list[Node] = []
    for child in await machine_type.get_children(refs=ua.ObjectIds.HasComponent):
        if await child.read_node_class() != ua.NodeClass.Object:
            continue
        type_id = (await child.read_type_definition()).Identifier
        name = (await child.read_browse_name()).Name
        if type_id in _STATE_TYPES:
            number = await (await child.get_child("0:StateNumber")).read_value()
            states[name] = _State(child.nodeid, int(number))
            names[child.nodeid] = name
        elif type_id == ua.ObjectIds.TransitionType:
            transition_nodes.append(child)
    transitions: dict[tuple[str, str], _Transition] = {}
    for node in transition_nodes:
        source = await node.get_referenced_nodes(refs=ua.ObjectIds.FromState)
        target = await node.get_referenced_nodes(refs=ua.ObjectIds.ToState)
        if len(source) != 1 or len(target) != 1:
            continue
        ends = (names.get(source[0].nodeid), names.get(target[0].nodeid))
        if ends[0] is None or ends[1] is None:
            continue
        number = await (await node.get_child("0:TransitionNumber")).read_value()
        name = (await node.read_browse_name()).Name
        transitions[(ends[0], ends[1])] = _Transition(name, node.nodeid, int(number))
    return states, transitions


async def _child(node: Node, *path: str) -> Node | None:
    try:
        return await node.get_child(list(path))
    except ua.UaError:
        return None


async def _child_or_property(node: Node, name: str, kind: ua.VariantType) -> Node:
    """The instance's optional property `name` (namespace 0), added when missing."""
    found = await _child(node, f"0:{name}")
    if found is not None:
        return found
    added: Node = await node.add_property(
        ua.NodeId(NamespaceIndex=node.nodeid.NamespaceIndex),
        ua.QualifiedName(name, 0),
        ua.Variant(0, kind),
        varianttype=kind,
    )
    return added


async def _write_available(machine: Node, name: str, node_ids: list[ua.NodeId], add: bool) -> None:
    """Write AvailableStates or AvailableTransitions (NodeId[]); add it only when `add`."""
    variable = await _child(machine, f"0:{name}")
    value = ua.Variant(node_ids, ua.VariantType.NodeId)
    if variable is None:
        if not add:
            return
        variable = await machine.add_variable(
            ua.NodeId(NamespaceIndex=machine.nodeid.NamespaceIndex),
            ua.QualifiedName(name, 0),
            value,
            datatype=ua.NodeId(ua.ObjectIds.NodeId),
        )
        await variable.write_value_rank(1)
        await variable.write_array_dimensions([0])
        return
    await variable.write_value(value)
