"""The CiA 402 state machine as data: statusword decoding, the transition table, checked walks."""

from __future__ import annotations

import pytest

from cdprctl_adapters.canopen import cia402
from cdprctl_adapters.canopen.cia402 import Cia402Error, Command, State, decode, next_state, path_to


@pytest.mark.parametrize("state", list(State))
def test_every_state_decodes_from_its_statusword_with_extra_bits(state):
    sw = cia402.STATUSWORD[state]
    assert decode(sw) is state
    # warning, remote, target reached and limit bits do not change the state
    assert decode(sw | cia402.Bit.WARNING | cia402.Bit.TARGET_REACHED | cia402.Bit.INTERNAL_LIMIT) is state


def test_known_statuswords_of_real_drives():
    assert decode(0x0250) is State.SWITCH_ON_DISABLED
    assert decode(0x0231) is State.READY_TO_SWITCH_ON
    assert decode(0x0233) is State.SWITCHED_ON
    assert decode(0x0637) is State.OPERATION_ENABLED
    assert decode(0x0617) is State.QUICK_STOP_ACTIVE
    assert decode(0x0218) is State.FAULT


def test_a_statusword_of_no_state_raises():
    with pytest.raises(Cia402Error, match="0x0001"):
        decode(0x0001)


@pytest.mark.parametrize(
    "start", [s for s in State if s not in (State.NOT_READY_TO_SWITCH_ON, State.FAULT_REACTION_ACTIVE)]
)
@pytest.mark.parametrize("goal", [State.OPERATION_ENABLED, State.SWITCH_ON_DISABLED])
def test_master_paths_are_what_the_device_table_does(start, goal):
    """The master's command sequence, played through the device-side table, ends where it expects."""
    state, prev = start, 0
    for cmd, expected in path_to(start, goal):
        if cmd is Command.FAULT_RESET:
            prev = 0
        state, number = next_state(state, int(cmd), prev)
        prev = int(cmd)
        assert state is expected and number is not None
    assert state is goal


def test_transition_numbers_of_the_standard():
    assert next_state(State.SWITCH_ON_DISABLED, 0x06) == (State.READY_TO_SWITCH_ON, 2)
    assert next_state(State.OPERATION_ENABLED, 0x02) == (State.QUICK_STOP_ACTIVE, 11)
    assert next_state(State.OPERATION_ENABLED, 0x0B) == (State.QUICK_STOP_ACTIVE, 11)  # bit 2 low = quick stop
    assert next_state(State.OPERATION_ENABLED, 0x00) == (State.SWITCH_ON_DISABLED, 9)
    # fault reset acts on the rising edge of bit 7 only
    assert next_state(State.FAULT, 0x80, 0x00) == (State.SWITCH_ON_DISABLED, 15)
    assert next_state(State.FAULT, 0x80, 0x80) == (State.FAULT, None)
    # an enable command does nothing in SWITCH ON DISABLED (no transition 2 first)
    assert next_state(State.SWITCH_ON_DISABLED, 0x0F) == (State.SWITCH_ON_DISABLED, None)


class FakeDrive:
    """A DriveAccess that runs the device table, optionally stuck in one state or faulting."""

    name = "fake drive"

    def __init__(self, state=State.SWITCH_ON_DISABLED, stuck_in=None, mode_shown=None):
        self.state, self.stuck_in, self.cw, self.mode, self.mode_shown = state, stuck_in, 0, 0, mode_shown
        self.written: list[int] = []

    def read_statusword(self):
        return cia402.STATUSWORD[self.state]

    def write_controlword(self, value):
        self.written.append(value)
        new, _ = next_state(self.state, value, self.cw)
        self.cw = value
        if self.state is not self.stuck_in:
            self.state = new

    def write_mode(self, mode):
        self.mode = mode

    def read_mode_display(self):
        return self.mode if self.mode_shown is None else self.mode_shown


def test_drive_to_operation_enabled_sends_the_standard_sequence():
    d = FakeDrive()
    seen = cia402.drive_to(d, State.OPERATION_ENABLED)
    assert d.written == [0x06, 0x07, 0x0F]
    assert [decode(s) for s in seen][-1] is State.OPERATION_ENABLED


def test_a_stuck_drive_raises_naming_its_state_after_the_timeout():
    d = FakeDrive(stuck_in=State.SWITCHED_ON)
    with pytest.raises(Cia402Error, match="did not reach OPERATION ENABLED within 0.05 s; it is in SWITCHED ON"):
        cia402.drive_to(d, State.OPERATION_ENABLED, cia402.Timeouts(state=0.05))


def test_fault_is_reset_only_when_allowed():
    with pytest.raises(Cia402Error, match="is in FAULT"):
        cia402.drive_to(FakeDrive(State.FAULT), State.OPERATION_ENABLED)
    d = FakeDrive(State.FAULT)
    cia402.drive_to(d, State.OPERATION_ENABLED, reset_faults=True)
    assert d.written == [0x00, 0x80, 0x06, 0x07, 0x0F] and d.state is State.OPERATION_ENABLED


def test_set_mode_reads_the_display_back():
    cia402.set_mode(FakeDrive(), 9, timeout=0.05)
    with pytest.raises(Cia402Error, match=r"0x6061\) shows 3 0.05 s after writing 9"):
        cia402.set_mode(FakeDrive(mode_shown=3), 9, timeout=0.05)
