"""What the serial and CAN backends share: the rig's messages above the transport.

:class:`RigLink` holds what ``docs/serial-protocol.md`` specifies above the codec: the
newest sample per read with its time on the host's clock and every command naming its
sample (section 4a), the watchdog clear after open and ``rearm`` (section 4), the CONFIG
at open and its retries (section 2), the refusal of a peer of another version (section
5), the counters, and a rig that restarted or stepped its clock (docs/faults.md): the next
:meth:`RigLink.read` raises :class:`~hal.base.HalRigFaultError` naming it. A transport
that fails raises :class:`~hal.base.HalLinkLostError`. A subclass implements
``open``/``close`` (calling :meth:`RigLink._link_opened` once open) and the ``_receive``,
``_wait_rx``, ``_send``, ``_send_config`` and ``_other_version`` hooks.
"""

from __future__ import annotations

from abc import abstractmethod

from hal.base import (
    STATUS_INVALID,
    STATUS_OK,
    STATUS_STALE,
    Device,
    HalLinkLostError,
    HalReadError,
    HalRigFaultError,
    NowNs,
    Sample,
)
from hal.protocol import (
    FLAG_CMD_ARM,
    FLAG_CMD_CLEAR_WATCHDOG,
    FLAG_SENSOR_FAULT,
    FLAG_WATCHDOG,
    PROTOCOL_VERSION,
    WATCHDOG_MS_MAX,
    WATCHDOG_MS_MIN,
    ConfigMsg,
    Message,
    SampleMsg,
    SeqUnwrapper,
    StatusMsg,
    TimingMsg,
)

#: CONFIG messages sent again while the rig's STATUS reports another watchdog time.
CONFIG_RETRIES = 5

_ARM = FLAG_CMD_ARM
_ARM_CLEAR = FLAG_CMD_ARM | FLAG_CMD_CLEAR_WATCHDOG

#: Drift allowed between the rig's clock and the host's, parts per million.
DRIFT_PPM = 100.0
#: STATUS messages that must bound the clock offset before sample times are mapped.
MIN_BOUNDS = 3
_SENT_RING = 256  # send times remembered (commands), a power of two
_RIG_WRAP_NS = (1 << 32) * 1000  # t_us is a u32 of microseconds
#: The rig's sample period (docs/serial-protocol.md, section 4a: 5 ms within 0.5 %), ns.
SAMPLE_PERIOD_NS = 5_000_000
#: A jump of the rig's clock (or sequence) against the host's between two samples beyond
#: this is a clock step (a restart); smaller ones show as the samples' age, ns.
STEP_NS = 100_000_000


class RigLink(Device):
    """Base of the backends that speak :mod:`hal.protocol` messages to the rig.

    Parameters
    ----------
    seq_bits : width of the rig's sample sequence number on this link (32 serial,
        16 CAN).
    now_ns : clock for :attr:`Sample.t_ns` (the host's receive time).
    rig_watchdog_s : the watchdog time to configure on the rig at open (s; ``None``: leave
        the rig's own).
    """

    #: Whether this link's STATUS carries ``watchdog_ms`` (serial: yes, the acknowledgement
    #: of a CONFIG; CAN: no room, the rig answers a CONFIG with a CONFIG of its own).
    status_carries_watchdog = True

    def __init__(self, seq_bits: int, now_ns: NowNs,
                 rig_watchdog_s: float | None = None) -> None:
        if rig_watchdog_s is not None and not (
                WATCHDOG_MS_MIN <= round(rig_watchdog_s * 1000) <= WATCHDOG_MS_MAX):
            raise ValueError(f"rig_watchdog_s={rig_watchdog_s} outside "
                             f"{WATCHDOG_MS_MIN / 1000}..{WATCHDOG_MS_MAX / 1000} s")
        self.rig_watchdog_s = rig_watchdog_s
        self._watchdog_ms_req = 0 if rig_watchdog_s is None else round(rig_watchdog_s * 1000)
        self._now_ns = now_ns
        self._seq_rx = SeqUnwrapper(seq_bits)
        self._cmd_seq = 0
        self._y_v = float("nan")
        self._u_applied_v = float("nan")
        self._flags = 0
        self._t_ns = 0
        self._t_rx_ns = 0  # host clock when the newest sample was decoded
        self._rig_t_us = 0  # the newest sample's rig clock (0 on CAN, which carries none)
        self._n_samples = 0
        self._n_stale = 0
        self._n_dup = 0
        self._n_status = 0
        self._n_unexpected = 0
        self._n_commands = 0
        self._rx_seq_raw = 0  # the newest decoded sample's seq as on the wire
        self._n_repeat = 0
        #: The rig's pairing report (STATUS; CAN: RigTiming): s2c_us, sample_age_us,
        #: answers_duplicate, answers_stale, answers_reordered (-1 before any).
        self.rig_timing: tuple[int, int, int, int, int] = (-1, -1, -1, -1, -1)
        #: The newest STATUS message (``None`` before any).
        self.last_status: StatusMsg | None = None
        # host send time (ns) and sequence number of recent commands, by seq % _SENT_RING
        self._sent_ns = [0] * _SENT_RING
        self._sent_seq = [-1] * _SENT_RING
        self._offset_at_ns = 0  # host time of the last clock-offset bound
        self._new_session()

    # ------------------------------------------------------------------ subclass hooks
    @abstractmethod
    def _receive(self) -> None:
        """Drain the transport, passing each decoded message to :meth:`_take` (waiting at
        most the read timeout when nothing is queued); :class:`HalReadError` when closed
        or failing."""

    @abstractmethod
    def _wait_rx(self, timeout_s: float) -> None:
        """Wait up to ``timeout_s`` for bytes or frames, pass what arrived to :meth:`_take`."""

    @abstractmethod
    def _send(self, u_v: float, flags: int, sample_seq: int) -> None:
        """Encode and transmit one command with the next sequence number
        (``self._cmd_seq += 1``), naming the sample ``sample_seq`` (its wire value);
        :class:`~hal.base.HalWriteError` on failure."""

    def _other_version(self) -> int | None:
        """The protocol version of a peer's CRC-valid frame of another version (None)."""
        return None

    def _send_config(self, watchdog_ms: int) -> None:
        """Transmit a CONFIG setting the rig's watchdog (links without one: nothing)."""

    def _link_opened(self) -> None:
        """Start a session: fresh per-session state, the configured watchdog time sent."""
        self._new_session()
        if self._watchdog_ms_req:
            self._config()

    def _new_session(self) -> None:
        """A fresh sequence, a watchdog clear pending, no clock offset, no CONFIG yet."""
        self._seq_rx.reset()
        self._clear_pending = True
        self._fresh = False
        self._offset_ns: int | None = None  # host - rig clock, lower bound (None: unknown)
        self._n_bounds = 0  # STATUS messages that bounded it
        for i in range(_SENT_RING):
            self._sent_seq[i] = -1
        #: The watchdog time the rig reported in its newest STATUS, ms (-1 before any).
        self.rig_watchdog_ms = -1
        self._n_config = 0
        self._config_pending = False
        self._answer_seq = 0  # the wire seq of the sample read() published last (0: none)
        self._last_answer = -1  # the sample the previous command named (-1: none)
        self._n_status_session = 0
        self._rig_fault = ""  # a restart or clock step seen, raised by the next read

    def _config(self) -> None:
        self._n_config += 1
        self._config_pending = False
        self._send_config(self._watchdog_ms_req)

    def _take(self, m: Message) -> None:
        """Account for one decoded message (newest sample wins)."""
        if type(m) is SampleMsg:
            # One unpack instead of five NamedTuple attribute lookups (the hot path).
            seq, t_us, y_v, u_applied_v, flags = m
            rx = self._seq_rx
            before, resyncs = rx.value, rx.resyncs
            if not rx.update(seq):
                self._n_dup += 1
                return
            now = self._now_ns()
            if before >= 0:  # the rig's sequence and clock must advance with the host's
                d_host = now - self._t_rx_ns
                d_rig = (((t_us - self._rig_t_us + (1 << 31)) & 0xFFFFFFFF) - (1 << 31)) * 1000
                ahead = (rx.value - before) * SAMPLE_PERIOD_NS - d_host
                if rx.resyncs != resyncs or ahead > STEP_NS:
                    self._stepped(f"rig restarted: its sample sequence went from "
                                  f"{self._rx_seq_raw} to {seq} in {d_host * 1e-6:.1f} ms (a "
                                  "reboot: the rig starts over not armed, its coil at its boot"
                                  " value)")
                elif d_rig < -STEP_NS or d_rig - d_host > STEP_NS:
                    self._stepped(f"rig clock stepped: it advanced {d_rig * 1e-6:+.1f} ms from "
                                  f"sample {self._rx_seq_raw} to {seq}, the host's "
                                  f"{d_host * 1e-6:.1f} ms (the sample times are not to be"
                                  " trusted)")
            self._y_v = y_v
            self._u_applied_v = u_applied_v
            self._flags = flags
            self._rig_t_us = t_us
            self._rx_seq_raw = seq
            self._t_rx_ns = now
            self._fresh = True
        elif type(m) is StatusMsg:
            self.last_status = m
            self._n_status += 1
            self._n_status_session += 1
            if self.status_carries_watchdog:  # serial: STATUS carries these (CAN: below)
                self.rig_timing = m[10:]  # s2c_us .. answers_reordered
                self.rig_watchdog_ms = m.watchdog_ms
            self._bound_offset(m.last_cmd_seq, m.uptime_ms)
            if (self._watchdog_ms_req and self.rig_watchdog_ms != self._watchdog_ms_req
                    and self._n_config <= CONFIG_RETRIES):
                self._config_pending = True
        elif type(m) is ConfigMsg:  # the rig's answer to a CONFIG (CAN)
            self.rig_watchdog_ms = m.watchdog_ms
        elif type(m) is TimingMsg:  # the rig's pairing report (CAN)
            self.rig_timing = m
        else:
            self._n_unexpected += 1

    def _stepped(self, reason: str) -> None:
        """The rig's clock or sequence jumped: the fault for the next read; the clock offset
        is mapped afresh."""
        self._rig_fault = reason
        self._offset_ns = None
        self._n_bounds = 0

    def _lost(self, what: str) -> HalLinkLostError:
        """The error of a link that is gone, saying when the rig's watchdog holds the coil."""
        e = HalLinkLostError(f"link lost: {self.name}: {what}")
        ms = self.rig_watchdog_ms if self.rig_watchdog_ms > 0 else self._watchdog_ms_req
        if ms > 0:
            e.holder = (f"the rig's watchdog, not the daemon, drives it to the safe value {ms} ms"
                        " after the last command the rig received")
        return e

    def _bound_offset(self, last_cmd_seq: int, uptime_ms: int) -> None:
        """A STATUS: the rig had received command ``last_cmd_seq`` by ``uptime_ms``."""
        i = last_cmd_seq % _SENT_RING
        if last_cmd_seq <= 0 or self._sent_seq[i] != last_cmd_seq:
            return  # CAN (no seq echo), or a command this session did not send
        now = self._now_ns()
        # uptime_ms is floored: the STATUS was written before uptime_ms + 1 ms
        bound = self._sent_ns[i] - ((uptime_ms + 1) * 1_000_000) % _RIG_WRAP_NS
        old = self._offset_ns
        if old is None:
            self._offset_ns = bound
        else:
            bound += round((old - bound) / _RIG_WRAP_NS) * _RIG_WRAP_NS
            decayed = old - int((now - self._offset_at_ns) * DRIFT_PPM * 1e-6)
            self._offset_ns = bound if bound > decayed else decayed
        self._offset_at_ns = now
        self._n_bounds += 1

    def _sample_host_ns(self, rx_ns: int) -> int:
        """The newest sample's sampling time on the host's clock (module docstring)."""
        off = self._offset_ns
        if off is None or self._n_bounds < MIN_BOUNDS:
            return rx_ns
        t = self._rig_t_us * 1000 + off
        t += round((rx_ns - t) / _RIG_WRAP_NS) * _RIG_WRAP_NS
        return t if t < rx_ns else rx_ns

    @property
    def rig_clock_offset_ns(self) -> int | None:
        """The tracked lower bound of ``host - rig`` clock (ns; ``None`` until
        :data:`MIN_BOUNDS` STATUS messages bounded it)."""
        return self._offset_ns if self._n_bounds >= MIN_BOUNDS else None

    def _add_rx_counters(self, out: dict[str, int]) -> dict[str, int]:
        """``out`` with samples, stale reads, lost/resynced/duplicate samples, commands
        naming an already named sample, and the rig's pairing report added."""
        s2c, age, dup, stale, reord = self.rig_timing
        out.update(
            samples=self._n_samples, stale_reads=self._n_stale, seq_lost=self._seq_rx.lost,
            seq_resyncs=self._seq_rx.resyncs, seq_duplicates=self._n_dup,
            config_sent=self._n_config, rig_watchdog_ms=self.rig_watchdog_ms,
            answers_repeated=self._n_repeat, rig_s2c_us=s2c, rig_sample_age_us=age,
            rig_answers_duplicate=dup, rig_answers_stale=stale, rig_answers_reordered=reord,
        )
        return out

    # ------------------------------------------------------------------ real time
    def read(self, out: Sample) -> None:
        """Fill ``out`` with the newest sample received since the last read (one that
        :meth:`wait_sample` already took counts): ``STATUS_OK`` (``STATUS_INVALID`` when the
        rig flags ``FLAG_SENSOR_FAULT``), else ``STATUS_STALE`` with the previous values;
        ``seq`` unwrapped (a repeated or older number is counted and dropped).
        :class:`~hal.base.HalRigFaultError` once after a restart or a clock step."""
        self._receive()
        if not self._n_status_session and self._other_version() is not None:
            raise HalReadError(
                f"{self.name}: the rig speaks protocol version {self._other_version()}, this"
                f" host version {PROTOCOL_VERSION} (docs/serial-protocol.md, section 5); update"
                " the rig's firmware or the host so that both speak the same version")
        if self._rig_fault:
            why, self._rig_fault = self._rig_fault, ""
            raise HalRigFaultError(why)
        if self._fresh:
            self._fresh = False
            self._answer_seq = self._rx_seq_raw
            self._t_ns = self._sample_host_ns(self._t_rx_ns)
            self._n_samples += 1
            out.status = STATUS_INVALID if self._flags & FLAG_SENSOR_FAULT else STATUS_OK
        else:
            self._n_stale += 1
            out.status = STATUS_STALE
        out.y_v = self._y_v
        out.t_ns = self._t_ns
        out.rx_ns = self._t_rx_ns
        out.seq = self._seq_rx.value
        out.u_applied_v = self._u_applied_v
        out.rig_flags = self._flags

    def wait_sample(self, deadline_ns: int) -> bool:
        """Block until a new sample arrives or the host clock passes ``deadline_ns``.

        For a rig-synchronous loop (:class:`maglev_rt.runtime.clock.RigClock`): the cycle
        starts when the period's sample is here. True if a sample not yet read is
        waiting; :attr:`sample_arrival_ns` is when it was decoded. Raises
        :class:`~hal.base.HalReadError` like :meth:`read`.
        """
        while not self._fresh:
            remaining_ns = deadline_ns - self._now_ns()
            if remaining_ns <= 0:
                self._wait_rx(0.0)  # drain what is queued, without waiting
                break
            self._wait_rx(remaining_ns * 1e-9)
        return self._fresh

    @property
    def sample_arrival_ns(self) -> int:
        """Host clock (ns) when the newest sample was decoded."""
        return self._t_rx_ns

    @property
    def sample_seq(self) -> int:
        """The newest sample's sequence number, unwrapped (-1 before any)."""
        return self._seq_rx.value

    def write(self, u_v: float) -> None:
        """Send a command arming the rig with ``u_v`` (V, within +-10 V), naming the sample
        the newest :meth:`read` published; the first after open or :meth:`rearm` also
        clears a latched rig watchdog trip."""
        if self._config_pending:
            self._config()
        # the time before the write: the rig may read the command before the write
        # returns (a host preempted inside it), and a later time would bound too high
        t_ns = self._now_ns()
        answer = self._answer_seq
        self._send(u_v, _ARM_CLEAR if self._clear_pending else _ARM, answer)
        if answer == self._last_answer:
            self._n_repeat += 1
        self._last_answer = answer
        i = self._cmd_seq % _SENT_RING
        self._sent_ns[i] = t_ns
        self._sent_seq[i] = self._cmd_seq
        self._clear_pending = False
        self._n_commands += 1

    # ------------------------------------------------------------------ extras
    def rearm(self) -> None:
        """Clear a latched rig watchdog trip with the next :meth:`write`."""
        self._clear_pending = True

    @property
    def u_applied_v(self) -> float:
        """Coil voltage the rig reported applying in its newest sample (V; NaN before any)."""
        return self._u_applied_v

    @property
    def rig_flags(self) -> int:
        """Flags of the newest sample (``hal.protocol.FLAG_*``)."""
        return self._flags

    @property
    def watchdog_tripped(self) -> bool:
        """True if the newest sample reports a latched rig watchdog trip."""
        return bool(self._flags & FLAG_WATCHDOG)
