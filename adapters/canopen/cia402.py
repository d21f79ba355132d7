"""The CiA 402 drive state machine as data, for both sides of the bus.

* :class:`State` and :func:`decode` turn a statusword (0x6041) into a state;
  :data:`STATUSWORD` gives the statusword a drive shows in each state.
* :class:`Command` holds the controlword (0x6040) commands;
  :data:`TRANSITIONS` is the table ``(state, command) -> (next state, transition number)``
  that an emulated drive executes (:func:`next_state`);
  :func:`path_to` is the shortest command sequence from a state to another.
* :func:`drive_to` walks a drive there through any :class:`DriveAccess`,
  checking every step against a named timeout; :func:`drive_all_to` walks
  several drives in parallel, one controlword round and one polling round
  per step for all of them; :func:`set_mode` writes the
  modes of operation (0x6060) and reads the display (0x6061) back. Every
  failure raises :class:`Cia402Error`: nothing is logged and carried on.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from enum import Enum, IntEnum
from typing import Protocol


class Cia402Error(Exception):
    """A drive did not do what the state machine asked, in time."""


class State(Enum):
    """Power drive system states (CiA 402 §6.2)."""

    NOT_READY_TO_SWITCH_ON = "NOT READY TO SWITCH ON"
    SWITCH_ON_DISABLED = "SWITCH ON DISABLED"
    READY_TO_SWITCH_ON = "READY TO SWITCH ON"
    SWITCHED_ON = "SWITCHED ON"
    OPERATION_ENABLED = "OPERATION ENABLED"
    QUICK_STOP_ACTIVE = "QUICK STOP ACTIVE"
    FAULT_REACTION_ACTIVE = "FAULT REACTION ACTIVE"
    FAULT = "FAULT"


class Command(IntEnum):
    """Controlword values of the device control commands (bit 7 = fault reset)."""

    SHUTDOWN = 0x0006
    SWITCH_ON = 0x0007
    DISABLE_OPERATION = 0x0007
    ENABLE_OPERATION = 0x000F
    DISABLE_VOLTAGE = 0x0000
    QUICK_STOP = 0x0002
    FAULT_RESET = 0x0080


class Mode(IntEnum):
    """Modes of operation (0x6060) this backend uses."""

    PROFILE_VELOCITY = 3
    CYCLIC_SYNC_VELOCITY = 9


class Bit(IntEnum):
    """Statusword bits beyond the state bits."""

    VOLTAGE_ENABLED = 1 << 4
    QUICK_STOP = 1 << 5  # 1 = not quick stopping
    WARNING = 1 << 7
    REMOTE = 1 << 9
    TARGET_REACHED = 1 << 10
    INTERNAL_LIMIT = 1 << 11


#: (mask, value) of the statusword in each state, CiA 402 table 30.
_DECODE: tuple[tuple[int, int, State], ...] = (
    (0x4F, 0x00, State.NOT_READY_TO_SWITCH_ON),
    (0x4F, 0x40, State.SWITCH_ON_DISABLED),
    (0x6F, 0x21, State.READY_TO_SWITCH_ON),
    (0x6F, 0x23, State.SWITCHED_ON),
    (0x6F, 0x27, State.OPERATION_ENABLED),
    (0x6F, 0x07, State.QUICK_STOP_ACTIVE),
    (0x4F, 0x0F, State.FAULT_REACTION_ACTIVE),
    (0x4F, 0x08, State.FAULT),
)

#: The statusword an (emulated) drive shows in each state: state bits, voltage and quick stop bits, remote.
STATUSWORD: dict[State, int] = {
    State.NOT_READY_TO_SWITCH_ON: 0x0000,
    State.SWITCH_ON_DISABLED: 0x0040 | Bit.REMOTE,
    State.READY_TO_SWITCH_ON: 0x0021 | Bit.VOLTAGE_ENABLED | Bit.REMOTE,
    State.SWITCHED_ON: 0x0023 | Bit.VOLTAGE_ENABLED | Bit.REMOTE,
    State.OPERATION_ENABLED: 0x0027 | Bit.VOLTAGE_ENABLED | Bit.REMOTE,
    State.QUICK_STOP_ACTIVE: 0x0007 | Bit.VOLTAGE_ENABLED | Bit.REMOTE,
    State.FAULT_REACTION_ACTIVE: 0x000F | Bit.VOLTAGE_ENABLED | Bit.REMOTE,
    State.FAULT: 0x0008 | Bit.REMOTE,
}


def decode(statusword: int) -> State:
    """The state a statusword shows; a word matching no state raises :class:`Cia402Error`."""
    for mask, value, state in _DECODE:
        if statusword & mask == value:
            return state
    raise Cia402Error(f"statusword 0x{statusword:04X} shows no CiA 402 state")


#: How a drive reads a controlword: (mask, value) per command, CiA 402 table 28. Order matters:
#: the first match wins (fault reset is an edge of bit 7, handled by :func:`next_state`).
_COMMAND_BITS: tuple[tuple[int, int, str], ...] = (
    (0x82, 0x00, "DISABLE_VOLTAGE"),
    (0x86, 0x02, "QUICK_STOP"),
    (0x87, 0x06, "SHUTDOWN"),
    (0x8F, 0x07, "SWITCH_ON"),  # = disable operation
    (0x8F, 0x0F, "ENABLE_OPERATION"),  # = switch on + enable operation
)

#: (state, command name) -> (next state, transition number). Automatic transitions (0, 1, 13, 14) are
#: the drive's own; transition 15 (fault reset) is the rising edge of bit 7 in FAULT.
TRANSITIONS: dict[tuple[State, str], tuple[State, int]] = {
    (State.SWITCH_ON_DISABLED, "SHUTDOWN"): (State.READY_TO_SWITCH_ON, 2),
    (State.READY_TO_SWITCH_ON, "SWITCH_ON"): (State.SWITCHED_ON, 3),
    (State.READY_TO_SWITCH_ON, "ENABLE_OPERATION"): (State.OPERATION_ENABLED, 3),  # 3 then 4
    (State.SWITCHED_ON, "ENABLE_OPERATION"): (State.OPERATION_ENABLED, 4),
    (State.OPERATION_ENABLED, "SWITCH_ON"): (State.SWITCHED_ON, 5),
    (State.SWITCHED_ON, "SHUTDOWN"): (State.READY_TO_SWITCH_ON, 6),
    (State.READY_TO_SWITCH_ON, "DISABLE_VOLTAGE"): (State.SWITCH_ON_DISABLED, 7),
    (State.READY_TO_SWITCH_ON, "QUICK_STOP"): (State.SWITCH_ON_DISABLED, 7),
    (State.OPERATION_ENABLED, "SHUTDOWN"): (State.READY_TO_SWITCH_ON, 8),
    (State.OPERATION_ENABLED, "DISABLE_VOLTAGE"): (State.SWITCH_ON_DISABLED, 9),
    (State.SWITCHED_ON, "DISABLE_VOLTAGE"): (State.SWITCH_ON_DISABLED, 10),
    (State.SWITCHED_ON, "QUICK_STOP"): (State.SWITCH_ON_DISABLED, 10),
    (State.OPERATION_ENABLED, "QUICK_STOP"): (State.QUICK_STOP_ACTIVE, 11),
    (State.QUICK_STOP_ACTIVE, "DISABLE_VOLTAGE"): (State.SWITCH_ON_DISABLED, 12),
    (State.QUICK_STOP_ACTIVE, "ENABLE_OPERATION"): (State.OPERATION_ENABLED, 16),
}

#: The controlword the master sends for each edge of :func:`path_to`'s graph.
_EDGE_COMMAND: dict[tuple[State, State], Command] = {
    (State.SWITCH_ON_DISABLED, State.READY_TO_SWITCH_ON): Command.SHUTDOWN,
    (State.READY_TO_SWITCH_ON, State.SWITCHED_ON): Command.SWITCH_ON,
    (State.SWITCHED_ON, State.OPERATION_ENABLED): Command.ENABLE_OPERATION,
    (State.OPERATION_ENABLED, State.SWITCHED_ON): Command.DISABLE_OPERATION,
    (State.SWITCHED_ON, State.READY_TO_SWITCH_ON): Command.SHUTDOWN,
    (State.READY_TO_SWITCH_ON, State.SWITCH_ON_DISABLED): Command.DISABLE_VOLTAGE,
    (State.OPERATION_ENABLED, State.READY_TO_SWITCH_ON): Command.SHUTDOWN,
    (State.OPERATION_ENABLED, State.SWITCH_ON_DISABLED): Command.DISABLE_VOLTAGE,
    (State.SWITCHED_ON, State.SWITCH_ON_DISABLED): Command.DISABLE_VOLTAGE,
    (State.OPERATION_ENABLED, State.QUICK_STOP_ACTIVE): Command.QUICK_STOP,
    (State.QUICK_STOP_ACTIVE, State.SWITCH_ON_DISABLED): Command.DISABLE_VOLTAGE,
    (State.FAULT, State.SWITCH_ON_DISABLED): Command.FAULT_RESET,
}


def command_of(controlword: int) -> str | None:
    """The device control command a controlword encodes (None for an unassigned pattern)."""
    for mask, value, name in _COMMAND_BITS:
        if controlword & mask == value:
            return name
    return None


def next_state(state: State, controlword: int, previous_controlword: int = 0) -> tuple[State, int | None]:
    """What a drive in ``state`` does with ``controlword``: (new state, transition number or None)."""
    if state is State.FAULT:
        if controlword & Command.FAULT_RESET and not previous_controlword & Command.FAULT_RESET:
            return State.SWITCH_ON_DISABLED, 15
        return state, None
    if state in (State.FAULT_REACTION_ACTIVE, State.NOT_READY_TO_SWITCH_ON):
        return state, None  # only the drive itself leaves these
    name = command_of(controlword)
    if name is None:
        return state, None
    return TRANSITIONS.get((state, name), (state, None))


def path_to(start: State, goal: State) -> list[tuple[Command, State]]:
    """Shortest list of (controlword, expected state) from ``start`` to ``goal`` (breadth-first)."""
    if start is goal:
        return []
    prev: dict[State, tuple[State, Command]] = {}
    queue = deque([start])
    while queue:
        s = queue.popleft()
        for (a, b), cmd in _EDGE_COMMAND.items():
            if a is s and b not in prev and b is not start:
                prev[b] = (s, cmd)
                if b is goal:
                    steps: list[tuple[Command, State]] = []
                    node = goal
                    while node is not start:
                        p, c = prev[node]
                        steps.append((c, node))
                        node = p
                    return steps[::-1]
                queue.append(b)
    raise Cia402Error(f"no controlword sequence leads from {start.value} to {goal.value}")


@dataclass(frozen=True)
class Timeouts:
    """How long each step may take (s)."""

    state: float = 0.5
    mode: float = 0.3
    poll: float = 0.002


class DriveAccess(Protocol):
    """What :func:`drive_to` and :func:`set_mode` need from a drive (SDO access on the bus)."""

    name: str

    def read_statusword(self) -> int: ...

    def write_controlword(self, value: int) -> None: ...

    def write_mode(self, mode: int) -> None: ...

    def read_mode_display(self) -> int: ...


def wait_state(drive: DriveAccess, goal: State, timeout: float, poll: float = 0.002) -> int:
    """Poll the statusword until it shows ``goal``; returns it, or raises with the state it is stuck in."""
    deadline = time.monotonic() + timeout
    while True:
        sw = drive.read_statusword()
        state = decode(sw)
        if state is goal:
            return sw
        if state in (State.FAULT, State.FAULT_REACTION_ACTIVE) and goal not in (State.FAULT,):
            raise Cia402Error(f"{drive.name}: went to {state.value} (statusword 0x{sw:04X}) on the way to {goal.value}")
        if time.monotonic() >= deadline:
            raise Cia402Error(
                f"{drive.name}: did not reach {goal.value} within {timeout:g} s; "
                f"it is in {state.value} (statusword 0x{sw:04X})"
            )
        time.sleep(poll)


def drive_to(
    drive: DriveAccess, goal: State, timeouts: Timeouts = Timeouts(), *, reset_faults: bool = False
) -> list[int]:
    """Walk a drive to ``goal`` one checked transition at a time; returns the statuswords seen.

    A drive in FAULT is reset only if ``reset_faults``; NOT READY TO SWITCH ON
    and FAULT REACTION ACTIVE are waited out (the drive leaves them itself).
    """
    seen = [drive.read_statusword()]
    state = decode(seen[-1])
    if state is State.NOT_READY_TO_SWITCH_ON:
        seen.append(wait_state(drive, State.SWITCH_ON_DISABLED, timeouts.state, timeouts.poll))
        state = State.SWITCH_ON_DISABLED
    elif state is State.FAULT_REACTION_ACTIVE:
        seen.append(wait_state(drive, State.FAULT, timeouts.state, timeouts.poll))
        state = State.FAULT
    if state is State.FAULT and goal is not State.FAULT:
        if not reset_faults:
            raise Cia402Error(
                f"{drive.name}: is in FAULT (statusword 0x{seen[-1]:04X}); "
                "clear the cause and reset it (or set reset_faults)"
            )
        drive.write_controlword(0)  # fault reset acts on the rising edge of bit 7
    for cmd, expected in path_to(state, goal):
        drive.write_controlword(int(cmd))
        seen.append(wait_state(drive, expected, timeouts.state, timeouts.poll))
    return seen


def set_mode(drive: DriveAccess, mode: int, timeout: float, poll: float = 0.002) -> None:
    """Write modes of operation (0x6060) and wait for the display (0x6061) to show it."""
    drive.write_mode(mode)
    deadline = time.monotonic() + timeout
    while True:
        shown = drive.read_mode_display()
        if shown == mode:
            return
        if time.monotonic() >= deadline:
            raise Cia402Error(
                f"{drive.name}: modes of operation display (0x6061) shows {shown} "
                f"{timeout:g} s after writing {mode} to 0x6060"
            )
        time.sleep(poll)


def wait_all(drives: Sequence[DriveAccess], goals: Sequence[State], timeout: float, poll: float = 0.002) -> list[int]:
    """Poll the statuswords of all ``drives`` round by round until each shows its goal; returns them.

    The first drive that goes to FAULT, or is not there when the timeout
    ends, raises :class:`Cia402Error` as :func:`wait_state` does.
    """
    deadline = time.monotonic() + timeout
    words: list[int | None] = [None] * len(drives)
    pending = list(range(len(drives)))
    while True:
        still = []
        late = time.monotonic() >= deadline
        for i in pending:
            drive, goal = drives[i], goals[i]
            sw = drive.read_statusword()
            state = decode(sw)
            if state is goal:
                words[i] = sw
                continue
            if state in (State.FAULT, State.FAULT_REACTION_ACTIVE) and goal is not State.FAULT:
                raise Cia402Error(
                    f"{drive.name}: went to {state.value} (statusword 0x{sw:04X}) on the way to {goal.value}"
                )
            if late:
                raise Cia402Error(
                    f"{drive.name}: did not reach {goal.value} within {timeout:g} s; "
                    f"it is in {state.value} (statusword 0x{sw:04X})"
                )
            still.append(i)
        pending = still
        if not pending:
            return [w for w in words if w is not None]
        time.sleep(poll)


def drive_all_to(
    drives: Sequence[DriveAccess],
    goal: State,
    timeouts: Timeouts = Timeouts(),
    *,
    reset_faults: bool = False,
    between: Callable[[], None] | None = None,
) -> list[list[int]]:
    """Walk every drive to ``goal`` in parallel: per step one controlword to each, then one wait for all.

    Each drive follows its own :func:`path_to` (drives found in different
    states take different paths; step k sends each its k-th command). FAULT
    is reset only if ``reset_faults``; NOT READY TO SWITCH ON and FAULT
    REACTION ACTIVE are waited out. ``between()`` runs after every step (it
    raises to stop before the next one). Returns the statuswords seen, per drive.
    """
    seen = [[d.read_statusword()] for d in drives]
    states = [decode(s[0]) for s in seen]
    for auto, then in (
        (State.NOT_READY_TO_SWITCH_ON, State.SWITCH_ON_DISABLED),
        (State.FAULT_REACTION_ACTIVE, State.FAULT),
    ):
        idx = [i for i, s in enumerate(states) if s is auto]
        if idx:
            for i, sw in zip(idx, wait_all([drives[i] for i in idx], [then] * len(idx), timeouts.state, timeouts.poll)):
                seen[i].append(sw)
                states[i] = then
    faulted = [i for i, s in enumerate(states) if s is State.FAULT and goal is not State.FAULT]
    for i in faulted:
        if not reset_faults:
            raise Cia402Error(
                f"{drives[i].name}: is in FAULT (statusword 0x{seen[i][-1]:04X}); "
                "clear the cause and reset it (or set reset_faults)"
            )
        drives[i].write_controlword(0)  # fault reset acts on the rising edge of bit 7
    paths = [path_to(s, goal) for s in states]
    for step in range(max((len(p) for p in paths), default=0)):
        active = [i for i, p in enumerate(paths) if len(p) > step]
        for i in active:
            drives[i].write_controlword(int(paths[i][step][0]))
        words = wait_all(
            [drives[i] for i in active], [paths[i][step][1] for i in active], timeouts.state, timeouts.poll
        )
        for i, sw in zip(active, words):
            seen[i].append(sw)
        if between is not None:
            between()
    return seen
