#!/usr/bin/env python3
"""A simulator of CiA 402 drives on the wire, for nursebot's end-to-end tests and bus bench.

Serves several simulated drives (one per Modbus unit id) over Modbus TCP on 127.0.0.1 and/or
Modbus RTU on a serial port (a socat pseudo-terminal pair in the tests), using pymodbus for the
framing. Each drive has its own CiA 402 state machine (controlword/statusword), profile position
mode with the set-point handshake, its own motion (a profile generator whose position demand
heads for the target within speed and acceleration limits and the master's profile values, and a
servo whose actual position follows that demand a little late), quick-stop deceleration, a
following error check (statusword bit 13, as CiA 402 defines it and robot-core's
cia402::FollowingErrorWatch computes it), a current reading from its acceleration and the load
it is given, and a communication watchdog. The register layout is nursebot's default one
(robot-core/src/hardware/file.rs, RegisterMap::DEFAULT; docs/HARDWARE.md): 32-bit values take two
registers, high word first.

Fault modes, switched per drive over a control port (one JSON object a line, answered with one):
  silent      stops answering (requests are read, never answered)
  late        answers `ms` milliseconds late
  exception   answers every request with Modbus exception 4 (server device failure)
  corrupt     answers with a corrupted CRC (RTU)
  drive-fault reports a drive fault (error code 0x2310, continuous over-current)
  stall       stops moving while it reports operation enabled: its actual position stays put
              while its demand runs on, so it sets its following error bit once the two are
              further apart than its window (0x6065) for longer than its time-out (0x6066)
  drop        closes the TCP connection on each request
Control requests:
  {"op": "fault", "unit": 2, "mode": "late", "ms": 60}   {"op": "clear", "unit": 2}
  {"op": "state"}   {"op": "load", "unit": 1, "permille": 300}   {"op": "quit"}
A drive's state includes `fault_on_monotonic_s`: when its fault mode was last switched on, on
CLOCK_MONOTONIC (Python's time.monotonic), which the tests set against the robot's fault record,
and `following_error_on_monotonic_s`: when it last set its following error bit, likewise.

Prints one line `READY` on stdout once it listens.
"""

import argparse
import asyncio
import json
import logging
import math
import os
import sys
import time

from pymodbus.constants import ExcCodes
from pymodbus.exceptions import NoSuchIdException
from pymodbus.server import ModbusSerialServer, ModbusTcpServer
from pymodbus.simulator import SimData, SimDevice

# The default register layout (RegisterMap::DEFAULT).
REG_STATUSWORD = 0
REG_POSITION = 1  # 2 registers
REG_CURRENT = 3
REG_ERROR = 4
REG_CONTROLWORD = 10
REG_TARGET = 11  # 2 registers
REG_MODE = 20
REG_PROFILE_VELOCITY = 21  # 2
REG_PROFILE_ACCEL = 23  # 2
REG_PROFILE_DECEL = 25  # 2
REG_QUICK_STOP_DECEL = 27  # 2
REG_WATCHDOG_MS = 29
REG_FOLLOWING_WINDOW = 30  # 2 registers, counts (0xFFFFFFFF: the check is off)
REG_FOLLOWING_TIMEOUT = 32  # ms
REGISTERS = 40

# Statusword and controlword bits (CiA 402).
SW_REMOTE = 1 << 9
SW_TARGET_REACHED = 1 << 10
SW_SETPOINT_ACK = 1 << 12
SW_FOLLOWING_ERROR = 1 << 13
CW_NEW_SETPOINT = 1 << 4
CW_FAULT_RESET = 1 << 7
CW_HALT = 1 << 8

STATE_BITS = {
    "NotReadyToSwitchOn": 0x0000,
    "SwitchOnDisabled": 0x0040,
    "ReadyToSwitchOn": 0x0031,
    "SwitchedOn": 0x0033,
    "OperationEnabled": 0x0037,
    "QuickStopActive": 0x0017,
    "FaultReactionActive": 0x001F,
    "Fault": 0x0018,
}

FAULT_MODES = ("silent", "late", "exception", "corrupt", "drive-fault", "stall", "drop")

# Error codes (CiA 402 / CiA 301).
ERROR_OVERCURRENT = 0x2310
ERROR_COMMUNICATION = 0x8130  # life guard / heartbeat: the watchdog ran out

# The simulation's own step, s: motion is integrated at this rate in the background.
STEP_S = 0.002
# Current per unit of acceleration, per mille per (counts/s^2) (ours: a rough motor constant).
CURRENT_PER_ACCEL = 0.002
# The servo's lag behind the profile generator's demand, s (ours: a stiff position loop with
# velocity feed-forward): the actual position follows the demand as a first-order lag, so a
# healthy drive at speed v trails its demand by about v * SERVO_LAG_S, which the following error
# window must stay above (robot-core's hardware::file default windows, docs/HARDWARE.md).
SERVO_LAG_S = 0.002
# Below this error, counts, the actual position is where the demand is (the servo has settled).
SERVO_SETTLED_COUNTS = 0.01
# A following error window that switches the check off (CiA 402): what a drive has until the
# master writes one, as on a drive whose check is not set up.
FOLLOWING_WINDOW_OFF = 0xFFFFFFFF


def transition(state, cw, reset_edge):
    """The drive's side of the CiA 402 state machine (as robot-core's cia402::drive_transition)."""
    shutdown = cw & 0x0087 == 0x0006
    switch_on = cw & 0x008F == 0x0007
    enable = cw & 0x008F == 0x000F
    disable_voltage = cw & 0x0082 == 0x0000
    quick_stop = cw & 0x0086 == 0x0002
    if state == "SwitchOnDisabled" and shutdown:
        return "ReadyToSwitchOn"
    if state == "ReadyToSwitchOn":
        if switch_on or enable:
            return "SwitchedOn"
        if disable_voltage or quick_stop:
            return "SwitchOnDisabled"
    if state == "SwitchedOn":
        if enable:
            return "OperationEnabled"
        if shutdown:
            return "ReadyToSwitchOn"
        if disable_voltage or quick_stop:
            return "SwitchOnDisabled"
    if state == "OperationEnabled":
        if quick_stop:
            return "QuickStopActive"
        if disable_voltage:
            return "SwitchOnDisabled"
        if shutdown:
            return "ReadyToSwitchOn"
        if switch_on:
            return "SwitchedOn"
    if state == "QuickStopActive":
        if enable:
            return "OperationEnabled"
        if disable_voltage:
            return "SwitchOnDisabled"
    if state == "Fault" and reset_edge:
        return "SwitchOnDisabled"
    return state


def s32(hi, lo):
    v = (hi << 16) | lo
    return v - (1 << 32) if v & 0x80000000 else v


def words(v):
    v &= 0xFFFFFFFF
    return [v >> 16, v & 0xFFFF]


class Drive:
    """One simulated CiA 402 drive."""

    def __init__(self, unit, position, speed_limit, accel_limit):
        self.unit = unit
        self.state = "SwitchOnDisabled"
        self.regs = [0] * REGISTERS
        self.regs[REG_FOLLOWING_WINDOW : REG_FOLLOWING_WINDOW + 2] = words(FOLLOWING_WINDOW_OFF)
        # The actual position and velocity (what the encoder reads).
        self.pos = float(position)
        self.vel = 0.0
        self.acc = 0.0
        # The profile generator's position demand and its velocity.
        self.demand = float(position)
        self.demand_vel = 0.0
        # The following error: how long it has been outside the window (None: inside), the bit.
        self.following_outside_s = None
        self.following_error = False
        # When bit 13 was last set, CLOCK_MONOTONIC seconds (None: never).
        self.following_on_s = None
        self.target = float(position)
        self.ack = False
        self.error = 0
        self.speed_limit = speed_limit
        self.accel_limit = accel_limit
        self.load_permille = 0
        self.fault_mode = None
        self.late_ms = 0
        # When the fault mode was last switched on, CLOCK_MONOTONIC seconds (the tests compare
        # it with the robot's own record of the fault: nursebot logs robot time 0 on that clock).
        self.fault_on_s = None
        self.last_heard = time.monotonic()
        self.requests = 0
        self.reaction_until = None
        self.publish()

    def profile(self, reg):
        return abs(s32(self.regs[reg], self.regs[reg + 1]))

    def heard(self):
        self.last_heard = time.monotonic()
        self.requests += 1

    def write(self, address, values):
        if address < 0 or address + len(values) > REGISTERS:
            return ExcCodes.ILLEGAL_ADDRESS
        before_cw = self.regs[REG_CONTROLWORD]
        for i, v in enumerate(values):
            self.regs[address + i] = v & 0xFFFF
        if address <= REG_CONTROLWORD < address + len(values):
            self.controlword(before_cw, self.regs[REG_CONTROLWORD])
        self.publish()
        return None

    def controlword(self, before, cw):
        edge = bool(cw & CW_FAULT_RESET) and not before & CW_FAULT_RESET
        was = self.state
        self.state = transition(self.state, cw, edge)
        if was == "Fault" and self.state != "Fault":
            self.error = 0
            if self.fault_mode == "drive-fault":
                # The fault is still there: it comes straight back.
                self.fault()
        if self.state == "OperationEnabled" and was != "OperationEnabled":
            self.target = self.pos
            self.follow_actual()
        new_sp = bool(cw & CW_NEW_SETPOINT)
        if self.state == "OperationEnabled" and new_sp and not self.ack:
            self.target = float(s32(self.regs[REG_TARGET], self.regs[REG_TARGET + 1]))
            self.ack = True
        elif not new_sp:
            self.ack = False

    def follow_actual(self):
        """The demand is set to the actual position (a halt, a quick stop, or not driving): the
        following error is nought and its bit clear. This is how a real drive's position demand
        behaves outside operation, and how a stalled drive's bit is cleared by the master's quick
        stop."""
        self.demand = self.pos
        self.demand_vel = self.vel
        self.following_outside_s = None
        self.following_error = False

    def check_following(self, dt):
        """Statusword bit 13 (as cia402::FollowingErrorWatch): set once |demand - actual| has been
        above the window for longer than the time-out, cleared once it is back inside."""
        window = s32(self.regs[REG_FOLLOWING_WINDOW], self.regs[REG_FOLLOWING_WINDOW + 1]) & 0xFFFFFFFF
        if window == FOLLOWING_WINDOW_OFF or abs(self.demand - self.pos) <= window:
            self.following_outside_s = None
            self.following_error = False
            return
        outside = 0.0 if self.following_outside_s is None else self.following_outside_s + dt
        self.following_outside_s = outside
        was = self.following_error
        self.following_error = outside > self.regs[REG_FOLLOWING_TIMEOUT] / 1000.0
        if self.following_error and not was:
            self.following_on_s = time.monotonic()

    def fault(self, code=ERROR_OVERCURRENT):
        if self.state in ("Fault", "FaultReactionActive"):
            return
        self.error = code
        self.state = "FaultReactionActive"

    def step(self, dt):
        now = time.monotonic()
        wd = self.regs[REG_WATCHDOG_MS]
        if (
            wd
            and self.state in ("OperationEnabled", "QuickStopActive")
            and now - self.last_heard > wd / 1000.0
        ):
            self.fault(ERROR_COMMUNICATION)
        if self.fault_mode == "drive-fault":
            self.fault()
        before = self.vel
        before_pos = self.pos
        qs = self.profile(REG_QUICK_STOP_DECEL) or self.accel_limit
        stalled = self.fault_mode == "stall"
        if self.state == "OperationEnabled" and not self.regs[REG_CONTROLWORD] & CW_HALT:
            # The profile generator: the demand heads for the target (whether or not the axis
            # follows it: a stalled drive's demand runs on).
            v_max = min(self.profile(REG_PROFILE_VELOCITY) or self.speed_limit, self.speed_limit)
            a_max = min(self.profile(REG_PROFILE_ACCEL) or self.accel_limit, self.accel_limit)
            d_max = min(self.profile(REG_PROFILE_DECEL) or self.accel_limit, self.accel_limit)
            err = self.target - self.demand
            # The speed from which it can still stop at the target.
            stop_v = math.sqrt(2.0 * d_max * abs(err))
            wanted = math.copysign(min(v_max, stop_v), err)
            if abs(err) < 0.5:
                wanted = 0.0
            rate = a_max if abs(wanted) > abs(self.demand_vel) else d_max
            self.demand_vel += max(-rate * dt, min(rate * dt, wanted - self.demand_vel))
            self.demand += self.demand_vel * dt
            if abs(self.target - self.demand) < 0.5 and self.demand_vel == 0.0:
                self.demand = self.target
            # The servo: the actual position follows the demand, a first-order lag behind; a
            # stalled axis does not move at all.
            if not stalled:
                gap = self.demand - self.pos
                if abs(gap) < SERVO_SETTLED_COUNTS:
                    self.pos = self.demand
                else:
                    self.pos = self.demand - gap * math.exp(-dt / SERVO_LAG_S)
            self.vel = (self.pos - before_pos) / dt
            self.check_following(dt)
        else:
            # Halt, quick stop, fault reaction, or not driving: brake to rest (a stalled axis is
            # at rest already); the demand follows the actual position.
            if stalled:
                self.vel = 0.0
            else:
                self.vel -= math.copysign(min(abs(self.vel), qs * dt), self.vel)
            self.pos += self.vel * dt
            self.follow_actual()
        if self.state == "FaultReactionActive" and self.vel == 0.0:
            self.state = "Fault"
        self.acc = (self.vel - before) / dt
        self.publish()

    def publish(self):
        sw = STATE_BITS[self.state] | SW_REMOTE
        if abs(self.target - self.pos) < 1.0 and abs(self.vel) < 1e-9:
            sw |= SW_TARGET_REACHED
        if self.ack:
            sw |= SW_SETPOINT_ACK
        if self.following_error and self.state in ("OperationEnabled", "QuickStopActive"):
            sw |= SW_FOLLOWING_ERROR
        self.regs[REG_STATUSWORD] = sw
        self.regs[REG_POSITION : REG_POSITION + 2] = words(int(round(self.pos)))
        current = self.load_permille + CURRENT_PER_ACCEL * abs(self.acc)
        self.regs[REG_CURRENT] = int(min(current, 32767)) & 0xFFFF
        self.regs[REG_ERROR] = self.error

    def describe(self):
        return {
            "state": self.state,
            "position": int(round(self.pos)),
            "velocity": self.vel,
            "target": int(round(self.target)),
            "demand": int(round(self.demand)),
            "following_error": self.following_error,
            "following_error_on_monotonic_s": self.following_on_s,
            "following_window": s32(self.regs[REG_FOLLOWING_WINDOW], self.regs[REG_FOLLOWING_WINDOW + 1]) & 0xFFFFFFFF,
            "following_timeout_ms": self.regs[REG_FOLLOWING_TIMEOUT],
            "error_code": self.error,
            "controlword": self.regs[REG_CONTROLWORD],
            "watchdog_ms": self.regs[REG_WATCHDOG_MS],
            "requests": self.requests,
            "fault_mode": self.fault_mode,
            "fault_on_monotonic_s": self.fault_on_s,
        }


class DriveBus:
    """The drives behind one server, in the shape pymodbus's request handlers call."""

    def __init__(self, drives):
        self.drives = drives
        self.servers = []

    def device_ids(self):
        return list(self.drives)

    def drive(self, unit):
        d = self.drives.get(unit)
        if d is None:
            raise NoSuchIdException(f"no drive {unit}")
        return d

    async def comm_fault(self, d):
        """Applies the drive's communication fault mode to one request."""
        mode = d.fault_mode
        if mode == "silent":
            # Its communication is dead both ways (a failed transceiver, a cut cable): the
            # request is not heard either, so its watchdog runs out and it stops by itself.
            d.requests += 1
            raise NoSuchIdException(f"drive {d.unit} is silent")
        d.heard()
        if mode == "late":
            await asyncio.sleep(d.late_ms / 1000.0)
        if mode == "drop":
            for server in self.servers:
                for conn in list(getattr(server, "active_connections", {}).values()):
                    if conn.transport:
                        conn.transport.close()
            raise NoSuchIdException(f"drive {d.unit} dropped the connection")
        if mode == "exception":
            return ExcCodes.DEVICE_FAILURE
        return None

    async def async_getValues(self, device_id, func_code, address, count=1):
        d = self.drive(device_id)
        if func_code != 23:
            exc = await self.comm_fault(d)
            if exc:
                return exc
        if address < 0 or address + count > REGISTERS:
            return ExcCodes.ILLEGAL_ADDRESS
        return list(d.regs[address : address + count])

    async def async_setValues(self, device_id, func_code, address, values):
        d = self.drive(device_id)
        exc = await self.comm_fault(d)
        if exc:
            return exc
        return d.write(address, list(values))


async def control(bus, reader, writer):
    """One control connection: JSON requests, JSON answers."""
    while line := await reader.readline():
        try:
            req = json.loads(line)
            op = req["op"]
            if op == "state":
                ans = {"drives": {str(u): d.describe() for u, d in bus.drives.items()}}
            elif op == "fault":
                d = bus.drive(int(req["unit"]))
                if req["mode"] not in FAULT_MODES:
                    raise ValueError(f"unknown fault mode {req['mode']}")
                d.fault_mode = req["mode"]
                d.late_ms = int(req.get("ms", 0))
                d.fault_on_s = time.monotonic()
                if d.fault_mode == "drive-fault":
                    d.fault()
                ans = {"ok": True}
            elif op == "clear":
                d = bus.drive(int(req["unit"]))
                d.fault_mode = None
                ans = {"ok": True}
            elif op == "load":
                bus.drive(int(req["unit"])).load_permille = int(req["permille"])
                ans = {"ok": True}
            elif op == "quit":
                writer.write(b'{"ok": true}\n')
                await writer.drain()
                sys.exit(0)
            else:
                ans = {"error": f"unknown op {op}"}
        except (KeyError, ValueError, NoSuchIdException) as e:
            ans = {"error": str(e)}
        writer.write((json.dumps(ans) + "\n").encode())
        await writer.drain()


async def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--tcp-port", type=int, help="serve Modbus TCP on 127.0.0.1:PORT")
    p.add_argument("--rtu-port", help="serve Modbus RTU on this serial device")
    p.add_argument("--baud", type=int, default=115200)
    p.add_argument("--control-port", type=int, required=True)
    p.add_argument(
        "--drive",
        action="append",
        default=[],
        metavar="UNIT:POSITION",
        help="a drive and its starting position, counts (repeat)",
    )
    p.add_argument(
        "--realtime-priority",
        type=int,
        default=0,
        help="run under SCHED_FIFO at this priority (0: normal scheduling)",
    )
    p.add_argument("--speed-limit", type=float, default=1.0e6, help="counts/s")
    p.add_argument("--accel-limit", type=float, default=1.0e7, help="counts/s^2")
    a = p.parse_args()
    if a.realtime_priority:
        # A real drive answers from its own processor, whatever else the robot's computer is
        # doing; a simulator sharing a busy machine with compilers is descheduled for tens of ms,
        # which the robot rightly takes for a drive that stopped answering. Under SCHED_FIFO it
        # answers as promptly as a drive (it sleeps between requests, so it takes little).
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(a.realtime_priority))
        except (PermissionError, OSError) as e:
            print(f"drive_sim: normal scheduling ({e}); answers may be late on a busy machine", file=sys.stderr)
    # pymodbus logs every unanswered request; the tests cause those on purpose.
    logging.getLogger("pymodbus").setLevel(logging.CRITICAL)
    drives = {}
    for spec in a.drive:
        unit, position = spec.split(":")
        drives[int(unit)] = Drive(int(unit), int(position), a.speed_limit, a.accel_limit)
    bus = DriveBus(drives)
    placeholder = SimDevice(1, simdata=SimData(0, count=REGISTERS))
    corrupting = lambda sending, data: (  # noqa: E731
        data[:-1] + bytes([data[-1] ^ 0xFF])
        if sending and data and data[0] in drives and drives[data[0]].fault_mode == "corrupt"
        else data
    )
    if a.tcp_port:
        tcp = ModbusTcpServer(
            placeholder,
            address=("127.0.0.1", a.tcp_port),
            ignore_missing_devices=True,
        )
        tcp.context = bus
        bus.servers.append(tcp)
        await tcp.serve_forever(background=True)
    if a.rtu_port:
        rtu = ModbusSerialServer(
            placeholder,
            port=a.rtu_port,
            baudrate=a.baud,
            ignore_missing_devices=True,
            trace_packet=corrupting,
        )
        rtu.context = bus
        bus.servers.append(rtu)
        await rtu.serve_forever(background=True)
    ctl = await asyncio.start_server(
        lambda r, w: control(bus, r, w), "127.0.0.1", a.control_port
    )
    print("READY", flush=True)
    async with ctl:
        last = time.monotonic()
        while True:
            await asyncio.sleep(STEP_S)
            now = time.monotonic()
            for d in drives.values():
                d.step(now - last)
            last = now


if __name__ == "__main__":
    try:
        asyncio.run(main())
    except KeyboardInterrupt:
        pass
