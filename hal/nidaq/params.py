"""The ``daq`` config section: the PCI-6221 channel map, pacing mode and commissioning limits.

Channel names, ranges and duplicates are checked here against what the NI PCI-6221 has, so a
wrong map is a config error naming the key, not a driver error at start-up. Scaling to mm and
kPa is not here: it is the rig's (``hal.rig``), the same for the sim and the card.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Literal

from hal.params import num
from hal.rig import RigParams

# What the NI PCI-6221 (M Series) has: 16 single-ended / 8 differential AI, 2 AO, 2 counters.
# AI input ranges are bipolar ±10/±5/±1/±0.2 V (DAQmx picks the smallest that holds
# [min_v, max_v]); AO is ±10 V; the ADC converts at most 250 kS/s (all channels together).
PCI_6221_AI_CHANNELS = 16
PCI_6221_AI_DIFF_CHANNELS = 8  # DIFF pairs aiK with ai(K+8)
PCI_6221_AO_CHANNELS = 2
PCI_6221_COUNTERS = 2
PCI_6221_AI_RANGES_V = (0.2, 1.0, 5.0, 10.0)
PCI_6221_AO_RANGE_V = 10.0
PCI_6221_MAX_CONVERT_HZ = 250_000.0

Product = Literal["PCI-6221", "PCI-6221 (37-pin)"]


@dataclass(frozen=True)
class Pinout:
    """The digital side of one connector variant: lines per port, which port lines are PFI
    lines, and the PFI lines each counter's encoder inputs A and B default to (rigd does not
    route them elsewhere, and the Z index is not used)."""

    port_lines: dict[int, int]
    pfi_ports: tuple[int, ...]  # PFI 0-7 on the first, PFI 8-15 on the second
    encoder_ab_pfi: dict[int, tuple[int, int]]

    def pfi_line(self, pfi: int) -> str:
        """``portX/lineY`` of PFI ``pfi``."""
        return f"port{self.pfi_ports[pfi // 8]}/line{pfi % 8}"


# M Series User Manual, the PCI-6221 pinouts and default counter terminals: on the 68-pin card
# P0.0-7 are DIO, P1.0-7 are PFI 0-7, P2.0-7 are PFI 8-15, ctr0 A/B = PFI 8/10, ctr1 A/B =
# PFI 3/11. The 37-pin card has P0.0-1 and P1.0-7 (PFI 0-7) only, ctr0 A/B = PFI 0/2, ctr1
# A/B = PFI 3/5.
PINOUTS: dict[str, Pinout] = {
    "PCI-6221": Pinout({0: 8, 1: 8, 2: 8}, (1, 2), {0: (8, 10), 1: (3, 11)}),
    "PCI-6221 (37-pin)": Pinout({0: 2, 1: 8}, (1,), {0: (0, 2), 1: (3, 5)}),
}
_DEVICE = re.compile(r"^Dev(\d+)$")
_AI = re.compile(r"^(Dev\d+)/ai(\d+)$")
_AO = re.compile(r"^(Dev\d+)/ao(\d+)$")
_CTR = re.compile(r"^(Dev\d+)/ctr(\d+)$")
_LINE = re.compile(r"^(Dev\d+)/port(\d+)/line(\d+)$")
_READBACK = re.compile(r"^(Dev\d+)/(ai\d+|_ao[01]_vs_aognd)$")

TerminalConfig = Literal["RSE", "NRSE", "DIFF"]
Decoding = Literal["X1", "X2", "X4"]
Pacing = Literal["software", "hardware"]
WaitMode = Literal["interrupt", "poll"]
DECODING_FACTOR = {"X1": 1, "X2": 2, "X4": 4}  # counts per encoder pulse


def ai_input_range_v(min_v: float, max_v: float) -> float | None:
    """The PCI-6221 input range (± V) DAQmx selects for [min_v, max_v]; None if none holds it."""
    for r in PCI_6221_AI_RANGES_V:
        if -r <= min_v and max_v <= r:
            return r
    return None


@dataclass(frozen=True)
class AIVoltageChannel:
    """An analog input measuring volts: physical channel, terminal configuration, range."""

    channel: str = "Dev1/ai0"
    terminal: TerminalConfig = "RSE"
    min_v: float = num(0.0, unit="V", doc="lowest expected signal")
    max_v: float = num(10.0, unit="V", doc="highest expected signal")

    def validate(self) -> Iterator[tuple[str, str, str]]:
        m = _AI.match(self.channel)
        if m is None:
            yield "channel", "an analog input 'DevN/aiK'", repr(self.channel)
        else:
            k = int(m.group(2))
            n = PCI_6221_AI_DIFF_CHANNELS if self.terminal == "DIFF" else PCI_6221_AI_CHANNELS
            if k >= n:
                yield (
                    "channel",
                    f"ai0..ai{n - 1} (the PCI-6221 in {self.terminal})",
                    repr(self.channel),
                )
        if not self.min_v < self.max_v:
            yield "max_v", f"a number > min_v ({self.min_v})", repr(self.max_v)
        elif ai_input_range_v(self.min_v, self.max_v) is None:
            yield (
                "min_v",
                "a range inside the PCI-6221's AI ranges ±0.2/±1/±5/±10 V",
                f"[{self.min_v}, {self.max_v}] V",
            )

    def pins(self) -> tuple[str, ...]:
        """Physical AI pins the channel occupies (DIFF takes aiK and ai(K+8))."""
        m = _AI.match(self.channel)
        if m is None:
            return (self.channel,)
        if self.terminal == "DIFF":
            dev, k = m.group(1), int(m.group(2))
            return (f"{dev}/ai{k}", f"{dev}/ai{k + PCI_6221_AI_DIFF_CHANNELS}")
        return (self.channel,)


@dataclass(frozen=True)
class EncoderChannel:
    """A quadrature linear encoder on a counter (``add_ci_lin_encoder_chan``).

    NI-DAQmx has no mm unit: ``units: meters`` has the driver scale counts to metres
    (``dist_per_pulse = mm_per_pulse / 1000``) and rigd multiplies by 1000; ``units: ticks`` reads
    raw counts and rigd scales by ``mm_per_pulse / decoding factor``. ``initial_position_mm`` is
    the position at task start (the encoder is incremental: home the piston there first).
    """

    counter: str = "Dev1/ctr0"
    decoding: Decoding = "X4"
    mm_per_pulse: float = num(
        0.04, unit="mm", gt=0.0, doc="distance per encoder pulse period (A or B)"
    )
    units: Literal["meters", "ticks"] = "meters"
    initial_position_mm: float = num(0.0, unit="mm")
    direction: Literal[1, -1] = 1

    def validate(self) -> Iterator[tuple[str, str, str]]:
        m = _CTR.match(self.counter)
        if m is None:
            yield "counter", "a counter 'DevN/ctrK'", repr(self.counter)
        elif int(m.group(2)) >= PCI_6221_COUNTERS:
            yield "counter", f"ctr0..ctr{PCI_6221_COUNTERS - 1} (the PCI-6221)", repr(self.counter)

    @property
    def mm_per_count(self) -> float:
        return self.mm_per_pulse / DECODING_FACTOR[self.decoding]


@dataclass(frozen=True)
class PositionChannel:
    """The position sensor: the analog signal (``kind: ai``) or a counter (``kind: encoder``)."""

    kind: Literal["ai", "encoder"] = "ai"
    ai: AIVoltageChannel = field(default_factory=AIVoltageChannel)
    encoder: EncoderChannel | None = None

    def validate(self) -> Iterator[tuple[str, str, str]]:
        if self.kind == "encoder" and self.encoder is None:
            yield "encoder", "an encoder mapping when kind is encoder", "null"


@dataclass(frozen=True)
class ValveChannel:
    """The valve command: an analog output and its range (the rig's valve range must fit)."""

    channel: str = "Dev1/ao0"
    min_v: float = num(0.0, unit="V")
    max_v: float = num(10.0, unit="V")

    def validate(self) -> Iterator[tuple[str, str, str]]:
        m = _AO.match(self.channel)
        if m is None:
            yield "channel", "an analog output 'DevN/aoK'", repr(self.channel)
        elif int(m.group(2)) >= PCI_6221_AO_CHANNELS:
            yield (
                "channel",
                f"ao0..ao{PCI_6221_AO_CHANNELS - 1} (the PCI-6221)",
                repr(self.channel),
            )
        r = PCI_6221_AO_RANGE_V
        if not self.min_v < self.max_v:
            yield "max_v", f"a number > min_v ({self.min_v})", repr(self.max_v)
        elif not (-r <= self.min_v and self.max_v <= r):
            yield (
                "min_v",
                f"a range inside the PCI-6221's AO range ±{r:g} V",
                (f"[{self.min_v}, {self.max_v}] V"),
            )


@dataclass(frozen=True)
class LimitSwitch:
    """A limit switch on a digital line; ``active`` is the line level that means tripped.

    ``low`` (the default) is the fail-safe wiring: a normally-closed contact holds the line high
    at rest, and a trip, a cut or unplugged wire or a lost supply all read low (the card's weak
    pull-down, or an external one) = tripped. ``high`` is a normally-open contact that closes to
    trip: a cut wire reads "not tripped", so it carries a standing warning."""

    line: str = "Dev1/port0/line0"
    active: Literal["high", "low"] = "low"

    def validate(self) -> Iterator[tuple[str, str, str]]:
        if _LINE.match(self.line) is None:
            yield "line", "a digital line 'DevN/portX/lineY'", repr(self.line)

    @property
    def wiring(self) -> str:
        """The wiring the config expects, in words."""
        if self.active == "low":
            return "normally-closed contact: high at rest, low = tripped; a cut wire reads tripped"
        return "normally-open contact: low at rest, high = tripped; A CUT WIRE READS NOT TRIPPED"


@dataclass(frozen=True)
class CheckParams:
    """Bounds for ``rigd hal check``: the ``--allow-motion`` pulse (a short, small valve pulse
    each way) and the ``--clocked`` run."""

    pulse_v: float = num(0.5, unit="V", gt=0.0, le=2.0, doc="valve offset from the null")
    pulse_s: float = num(0.2, unit="s", gt=0.0, le=1.0, doc="how long each pulse lasts")
    clocked_s: float = num(
        2.0, unit="s", gt=0.0, le=60.0, doc="how long --clocked runs hardware-timed ticks"
    )
    max_late_ticks: int = num(0, ge=0, doc="late ticks --clocked accepts")
    readback_tolerance_v: float = num(
        0.05, unit="V", gt=0.0, le=1.0, doc="largest AO read-back error at the null accepted"
    )
    readback_channel: str | None = field(
        default=None,
        metadata={
            "doc": "the AI channel --clocked reads the valve AO back on: the M Series internal "
            "DevN/_aoK_vs_aognd (null, the default), or a spare DevN/aiK wired to the AO pin"
        },
    )

    def validate(self) -> Iterator[tuple[str, str, str]]:
        ch = self.readback_channel
        if ch is not None and _READBACK.match(ch) is None:
            yield (
                "readback_channel",
                "an analog input 'DevN/aiK' or 'DevN/_aoK_vs_aognd', or null",
                repr(ch),
            )


@dataclass(frozen=True)
class DaqParams:
    """The ``daq`` section: which card channels are the valve, the sensors and the switches."""

    device: str = "Dev1"
    pacing: Pacing = "hardware"
    valve: ValveChannel = field(default_factory=ValveChannel)
    position: PositionChannel = field(default_factory=PositionChannel)
    pressure_a: AIVoltageChannel | None = field(
        default_factory=lambda: AIVoltageChannel(channel="Dev1/ai1")
    )
    pressure_b: AIVoltageChannel | None = field(
        default_factory=lambda: AIVoltageChannel(channel="Dev1/ai2")
    )
    limit_switches: tuple[LimitSwitch, ...] = (LimitSwitch(),)
    valve_enable_line: str | None = None
    # The enable line as a charge pump: toggled on every tick's write while the valve is enabled,
    # for an external retriggerable monostable (or a safety relay's watchdog input) that powers
    # the valve only while the pulses come (docs/real-rig.md). false: a level, high while armed.
    valve_enable_pump: bool = False
    no_valve_enable: str | None = field(
        default=None,
        metadata={
            "doc": "the rig has no valve enable line, and why; without one (and without this) "
            "the verbs that drive the valve refuse to start on the card"
        },
    )
    product: Product = "PCI-6221"
    ai_convert_rate_hz: float = num(
        100_000.0,
        unit="Hz",
        gt=0.0,
        le=PCI_6221_MAX_CONVERT_HZ,
        doc="AI convert clock: the channels of a sample are converted this fast after its edge",
    )
    wait_mode: WaitMode = "interrupt"
    io_timeout_s: float = num(
        0.05, unit="s", gt=0.0, le=10.0, doc="longest a read, write or clock wait may block"
    )
    report_missed_samples: bool = True
    late_errors_to_warnings: bool = True
    check: CheckParams = field(default_factory=CheckParams)

    def ai_channels(self) -> list[tuple[str, AIVoltageChannel]]:
        """The AI channels in task order, with their role."""
        out: list[tuple[str, AIVoltageChannel]] = []
        if self.position.kind == "ai":
            out.append(("position", self.position.ai))
        if self.pressure_a is not None:
            out.append(("pressure_a", self.pressure_a))
        if self.pressure_b is not None:
            out.append(("pressure_b", self.pressure_b))
        return out

    def validate(self) -> Iterator[tuple[str, str, str]]:
        if _DEVICE.match(self.device) is None:
            yield "device", "a device name 'DevN'", repr(self.device)
            return
        named: list[tuple[str, str]] = [("valve.channel", self.valve.channel)]
        if self.position.kind == "encoder" and self.position.encoder is not None:
            named.append(("position.encoder.counter", self.position.encoder.counter))
        keys = {"position": "position.ai", "pressure_a": "pressure_a", "pressure_b": "pressure_b"}
        pins: dict[str, str] = {}
        for role, ch in self.ai_channels():
            key = f"{keys[role]}.channel"
            if ch.channel.split("/", 1)[0] != self.device:
                yield key, f"a channel on the device {self.device!r}", repr(ch.channel)
            for pin in ch.pins():
                if pin in pins:
                    yield (
                        key,
                        f"a pin not already used by daq.{pins[pin]}",
                        f"{ch.channel} ({ch.terminal}) uses {pin}",
                    )
                else:
                    pins[pin] = key
        for i, sw in enumerate(self.limit_switches):
            named.append((f"limit_switches[{i}].line", sw.line))
        if self.valve_enable_line is not None:
            if _LINE.match(self.valve_enable_line) is None:
                yield (
                    "valve_enable_line",
                    "a digital line 'DevN/portX/lineY', or null",
                    repr(self.valve_enable_line),
                )
            else:
                named.append(("valve_enable_line", self.valve_enable_line))
            if self.no_valve_enable is not None:
                yield (
                    "no_valve_enable",
                    "null when daq.valve_enable_line is set",
                    repr(self.no_valve_enable),
                )
        elif self.no_valve_enable is not None and not self.no_valve_enable.strip():
            yield "no_valve_enable", "the reason this rig has no valve enable line", "''"
        yield from self._check_digital_pins(named)
        seen: dict[str, str] = {}
        for key, name in named:
            if name.split("/", 1)[0] != self.device:
                yield key, f"a channel on the device {self.device!r}", repr(name)
            if name in seen:
                yield key, f"a channel not already used by daq.{seen[name]}", repr(name)
            else:
                seen[name] = key
        if self.pacing == "hardware" and not self.ai_channels():
            yield (
                "pacing",
                "software, or at least one AI channel (the AI sample clock paces the loop)",
                "hardware with no AI channel",
            )

    def _check_digital_pins(self, named: list[tuple[str, str]]) -> Iterator[tuple[str, str, str]]:
        """The digital lines exist on this connector variant, and none is a pin an encoder's
        counter takes (its A and B inputs are PFI lines, which are port lines too)."""
        pinout = PINOUTS[self.product]
        taken: dict[str, str] = {}
        enc = self.position.encoder if self.position.kind == "encoder" else None
        if enc is not None and (m := _CTR.match(enc.counter)) is not None:
            ab = pinout.encoder_ab_pfi.get(int(m.group(2)))
            for name, pfi in zip(("A", "B"), ab or (), strict=False):
                taken[f"{self.device}/{pinout.pfi_line(pfi)}"] = (
                    f"daq.position.encoder.counter ({enc.counter} input {name} is PFI {pfi})"
                )
        lines = [(k, n) for k, n in named if k.startswith(("limit_switches", "valve_enable"))]
        for key, name in lines:
            m = _LINE.match(name)
            if m is None:
                continue
            port, line = int(m.group(2)), int(m.group(3))
            if line >= pinout.port_lines.get(port, 0):
                ports = ", ".join(f"port{p}/line0..{n - 1}" for p, n in pinout.port_lines.items())
                yield key, f"a line the {self.product} has ({ports})", repr(name)
            elif name in taken:
                yield key, f"a line not already used by {taken[name]}", repr(name)

    def readback_channel(self) -> str:
        """The AI channel the valve AO is read back on (``check.readback_channel``, else the M
        Series internal channel of the valve's AO)."""
        if self.check.readback_channel is not None:
            return self.check.readback_channel
        k = self.valve.channel.rsplit("/ao", 1)[1]
        return f"{self.device}/_ao{k}_vs_aognd"

    def enable_refusal(self) -> str | None:
        """Why a verb that drives the valve on the card must not start, or None: without an
        enable line the valve is live from power-up (the AO's 0 V is full flow one way) and on
        every path software cannot cover, and the config must say so on purpose."""
        if self.valve_enable_line is not None or self.no_valve_enable is not None:
            return None
        return (
            "daq.valve_enable_line is not set: wire the valve's enable input or a relay in its "
            "supply to a DO line and name it there (docs/real-rig.md), or, for a rig that has "
            "none, say why in daq.no_valve_enable"
        )

    def standing_warnings(self) -> list[str]:
        """What status and the log keep saying about this wiring."""
        out = []
        if self.valve_enable_line is None and self.no_valve_enable is not None:
            out.append(
                f"no valve enable line (daq.no_valve_enable: {self.no_valve_enable}): the valve "
                "is live whenever the AO is, from power-up (0 V) until rigd writes the null"
            )
        for sw in self.limit_switches:
            if sw.active == "high":
                out.append(
                    f"limit switch {sw.line} is active high (a normally-open contact): a cut "
                    "wire reads not tripped"
                )
        return out

    def check_rig(self, rig: RigParams) -> Iterator[tuple[str, str, str]]:
        """Checks across sections: the rig's valve range must fit the AO channel's range, and
        a sample's AI conversions must fit in one loop period."""
        n_ai = len(self.ai_channels())
        if n_ai and n_ai / self.ai_convert_rate_hz >= rig.period_s:
            yield (
                "ai_convert_rate_hz",
                f"a rate converting the {n_ai} AI channels within one loop period "
                f"(> {n_ai * rig.loop_rate_hz:g} Hz at rig.loop_rate_hz {rig.loop_rate_hz:g})",
                f"{self.ai_convert_rate_hz:g} Hz",
            )
        v = rig.valve
        if not (self.valve.min_v <= v.min_v and v.max_v <= self.valve.max_v):
            yield (
                "valve.max_v",
                f"an AO range holding the rig's valve range [{v.min_v}, {v.max_v}] V",
                f"[{self.valve.min_v}, {self.valve.max_v}] V",
            )
