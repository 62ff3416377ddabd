"""Stamped-input scheduling of an observer: when each measurement is filtered, what is published.

The observer node hands every message to an :class:`ObserverRuntime` and calls
:meth:`~ObserverRuntime.poll` after each one and on its timers; ``poll`` returns the
estimates to publish (``evie_estimator.observers.estimates.Estimate``). Everything the filter
sees is keyed by the messages' own stamps (never by arrival times), so a replay of the same
measurements and inputs gives the same estimates whatever the timing. The runtime keeps the
schedule and the filter's state and orchestrates three helpers:

- the input gate (``evie_estimator.observers.inputs``): which measurements and inputs are
  taken (ranges, stamps, the time line and its restarts), the held inputs, the input of a
  sample;
- the measurement gate (``evie_estimator.observers.measurement_gate``): whether a taken
  sample is filtered, its height alone, or predicted (a spike, a stuck reading, no echo);
- the status tracker (``evie_estimator.observers.health``): STALE, MISMATCH, DEGRADED or
  OK, and the counters.

The schedule. A measurement of sample t_k is filtered **as soon as its inputs are in**
(``evie_model.timebase``: the pump command answering the previous sample, and, with a known
external force, the force stamped t_k). In lockstep that is always at once, because the
simulator publishes sample k only after that command; in real time the runtime waits for a
late input at most ``input_timeout`` [s] (wall clock) and then takes what it has. The filter
predicts ``n - 1`` model steps from the last filtered sample, ``n = round((t_k - t_last) /
dt)`` (at most ``max_predict_steps``), then corrects through the measurement gate; a
measurement whose height is ``+inf`` (no echo) or that the input gate finds unusable is a
missing sample, answered with its prediction; a measurement less than half a step after the
last one is superseded (a sensor faster than the model).

Without measurements the runtime publishes the open-loop prediction of each sample once the
node clock is a whole step past it, STALE after ``sensor_timeout``; a measurement that comes
after its sample's prediction was published is filtered, and its estimate follows as a
correction with its own (older) stamp; every other estimate is newer than the last.

Every estimate carries its standard deviations, and every sample the gate filtered whole
feeds the online model check (``evie_estimator.observers.trust``, ``model_check``). A new time
line (a restarted source, ``observers.inputs``) restarts the filter from its first samples:
one forged stamp never blinds the observer, and a restart costs a few samples.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike

from evie_estimator.errors import ObserverModelError
from evie_estimator.observers.estimates import Estimate, Estimator
from evie_estimator.observers.health import StatusTracker
from evie_estimator.observers.inputs import InputGate
from evie_estimator.observers.measurement_gate import GateConfig, MeasurementGate
from evie_estimator.observers.model_check import CheckConfig, input_band
from evie_estimator.observers.trust import EstimateTrust
from evie_model.error_model import ErrorModel
from evie_model.status import Status
from evie_model.timebase import InputKind
from evie_ros_common.robot import K_THRUST

__all__ = ["RuntimeConfig", "ObserverRuntime"]


@dataclass(frozen=True)
class RuntimeConfig:
    """Gating and timing of the runtime.

    Attributes
    ----------
    sensor_timeout : float
        Without an accepted measurement for this long [s] predictions are STALE (node
        clock), and so is :meth:`ObserverRuntime.wall_status` (wall clock: a frozen
        simulator stops both the samples and its clock).
    height_range : tuple of float
        Physically possible heights [m]; measurements outside are dropped.
    velocity_range : tuple of float
        Physically possible velocities [m/s]; measurements outside are dropped.
    innovation_threshold : float
        Normalised innovation squared above which the status is DEGRADED (chi^2, 2 dof:
        13.8 is exceeded with probability 1e-3 when the model holds).
    degraded_hold : float
        A dropped input keeps the status DEGRADED this long [s] (node clock).
    max_predict_steps : int
        Longest open-loop prediction across a measurement gap [steps]; older gaps are
        bridged with this many steps (the stable model has forgotten its state by then).
    thrust_coefficient : float
        Pump thrust per voltage squared, ``u_thrust = k_T V^2`` [N/V^2].
    voltage_limit : float
        Pump commands with ``|V|`` above this are dropped [V].
    input_timeout : float
        Longest wait for a measurement's inputs [s] (wall clock); then it is filtered with
        the inputs at hand and counted as ``late_inputs``.
    stamp_jump : float
        A stamp more than this [s] ahead of the time line is not on it.
    timeline_confirm : int
        Measurements in a row on a time line of their own that start a new one.
    check : CheckConfig
        The online model check (``evie_estimator.observers.model_check``).
    gate : GateConfig
        The measurement gate (``measurement_gate``: spikes, stuck readings, no echo).
    """

    sensor_timeout: float = 0.1
    height_range: tuple[float, float] = (-0.005, 0.2)
    velocity_range: tuple[float, float] = (-2.0, 2.0)
    innovation_threshold: float = 25.0
    degraded_hold: float = 1.0
    max_predict_steps: int = 1000
    thrust_coefficient: float = K_THRUST
    voltage_limit: float = 48.0
    input_timeout: float = 0.02
    stamp_jump: float = 1.0
    timeline_confirm: int = 5
    check: CheckConfig = field(default_factory=CheckConfig)
    gate: GateConfig = GateConfig()


class ObserverRuntime:
    """Feeds stamped measurements and inputs to an estimator on its model grid.

    Parameters
    ----------
    observer : Estimator
        The lifted or the dictionary observer, or the physics EKF.
    config : RuntimeConfig
    external : {"sample", "command"} or None
        How a known external force stream is stamped (``evie_model.timebase``); None:
        no such stream, the external force input is 0.
    error_model : ErrorModel, optional
        The model's held-out error (``evie_estimator.observers.trust.error_model_of``): the
        bands and the check's calibration; None: the filter's own variance.

    Raises
    ------
    ObserverModelError
        If the estimator has an input not in ``observers.inputs.KNOWN_INPUTS``, or one twice.
    """

    def __init__(self, observer: Estimator, config: RuntimeConfig,
                 external: InputKind | None = None,
                 error_model: ErrorModel | None = None) -> None:
        self._cfg = config
        self._dt_ns = round(observer.dt * 1e9)
        self._error_model = error_model
        self._inputs = InputGate(config, external, tuple(observer.inputs), observer.u0)
        self._adopt(observer)
        self._gate = MeasurementGate(config.gate, observer.dt)
        # stamp, h, w, wall arrival, usable: the samples waiting for their inputs
        self._pending: deque[tuple[int, float, float, int, bool]] = deque()
        self._t_anchor: int | None = None  # stamp of the last filtered measurement
        self._anchor: object | None = None  # filter state after it
        self._chain: object | None = None  # prediction state after the last published one
        self._t_pub: int | None = None  # newest published stamp
        self._clock_offset = 0  # node time minus sample time at the last accepted sample
        self._last: Estimate | None = None
        self._health = StatusTracker(config)
        self._X_anchor = np.zeros(4)

    def _set_observer(self, observer: Estimator) -> None:
        self._inputs.set_inputs(tuple(observer.inputs), observer.u0)
        self._adopt(observer)

    def _adopt(self, observer: Estimator) -> None:
        """Drive ``observer``, whose inputs the input gate has taken."""
        self._obs = observer
        self.trust = EstimateTrust(observer, self._error_model, self._cfg.check)
        self._band = input_band(self._cfg.check, tuple(observer.inputs),
                                self._cfg.thrust_coefficient)

    # -- read-only state -------------------------------------------------------------------
    @property
    def observer(self) -> Estimator:
        return self._obs

    @property
    def config(self) -> RuntimeConfig:
        return self._cfg

    @property
    def drops(self) -> dict[str, int]:
        """Dropped inputs, keyed ``"<stream>.<reason>"`` (``observers.inputs``:
        ``INPUT_STREAMS``, ``DROP_REASONS``)."""
        return self._health.drops

    @property
    def counts(self) -> dict[str, int]:
        """Accepted, superseded and late measurements, late inputs, open-loop predicted
        steps, new time lines, STALE episodes, and updates out of the estimator's
        identified range."""
        return {**self._health.counts, **self._gate.counts}

    @property
    def input_gate(self) -> InputGate:
        """The input gate (the held inputs, the time line; ``observers.inputs``)."""
        return self._inputs

    @property
    def gate(self) -> MeasurementGate:
        """The measurement gate (its counts and its latest verdicts)."""
        return self._gate

    @property
    def started(self) -> bool:
        """True once a measurement has been filtered."""
        return self._anchor is not None

    @property
    def pending(self) -> int:
        """Measurements waiting for their inputs."""
        return len(self._pending)

    @property
    def last(self) -> Estimate | None:
        """The newest published estimate."""
        return self._last

    def reconfigure(self, observer: Estimator | None = None,
                    config: RuntimeConfig | None = None) -> None:
        """Swap in a new config and/or an observer with new gains on the same model.

        The filter carries on from the current prior estimate (converted through ``X``, so
        a change of lifted form is fine).
        """
        if config is not None:
            check_changed = config.check != self._cfg.check
            self._cfg = config
            self._health.config = config
            self._gate.config = config.gate
            self._inputs.reconfigure(config)
            if check_changed and observer is None:
                self.trust = EstimateTrust(self._obs, self._error_model, config.check)
            self._band = input_band(config.check, tuple(self._obs.inputs),
                                    config.thrust_coefficient)
        if observer is None:
            return
        if round(observer.dt * 1e9) != self._dt_ns:
            raise ObserverModelError("a new observer must run at the same dt")
        self._gate.reset()
        if self._anchor is None:
            self._set_observer(observer)
            return
        self._obs.restore(self._anchor)
        t_next = self._t_anchor + self._dt_ns
        X_next = self._obs.prior(self._inputs.inputs_at(t_next))
        self._set_observer(observer)
        observer.reset(X_next, self._inputs.inputs_at(t_next))
        self._anchor, self._chain = observer.snapshot(), None

    # -- inputs ----------------------------------------------------------------------------
    def add_measurement(self, stamp_ns: int, height: float, velocity: float, now_ns: int,
                        wall_ns: int) -> str | None:
        """Queue a measurement of sample time ``stamp_ns`` [ns], received at node time
        ``now_ns`` and wall time ``wall_ns``.

        Returns None if accepted, otherwise the drop reason (``observers.inputs.DROP_REASONS``;
        the input gate's verdict, counted by the status tracker). Only a usable
        measurement moves the time line on; a sample on it whose values are unusable
        (non-finite, outside the physical range) is still a sample: it is answered with its
        prediction as soon as its inputs are in, so a lockstep loop never waits on a bad
        measurement.
        """
        verdict = self._inputs.measurement(stamp_ns, height, velocity)
        if verdict in ("no_echo", "non_finite", "out_of_range"):
            if verdict == "no_echo":  # (REP 117): a missing sample, answered predicted
                self._gate.no_echo()
            if self._is_next_sample(stamp_ns):
                self._pending.append((stamp_ns, height, velocity, wall_ns, False))
            return None if verdict == "no_echo" else self._health.drop("state", verdict, now_ns)
        if verdict == "new_timeline":
            self._restart()
        elif verdict != "ok":
            return self._health.drop("state", verdict, now_ns)
        self._health.received(now_ns, wall_ns)
        self._clock_offset = max(0, now_ns - stamp_ns)  # (a sample may beat its /clock)
        self._pending.append((stamp_ns, height, velocity, wall_ns, True))
        return None

    def _is_next_sample(self, stamp_ns: int) -> bool:
        """Whether an unusable measurement stands for the next sample, which nothing has
        answered or claimed yet (the only one it may be answered for: a flood of bad values
        must not publish a prediction each)."""
        if self._anchor is None or not self._inputs.timeline.on_line(stamp_ns):
            return False
        last = max(self._t_pub or 0, self._t_anchor,
                   self._pending[-1][0] if self._pending else 0)
        return round((stamp_ns - last) / self._dt_ns) == 1

    def _restart(self) -> None:
        """A new time line: forget the filter, the queue and every held input."""
        self._health.restart()
        self._pending.clear()
        self._inputs.clear()
        self._t_anchor = self._anchor = self._chain = self._t_pub = self._last = None
        self.trust.restart()
        self._gate.reset()

    def add_pump_voltage(self, stamp_ns: int, voltage: float, now_ns: int) -> str | None:
        """A pump command [V] stamped with the sample it answers (thrust ``k_T V^2``).

        Returns None if accepted, else the drop reason.
        """
        reason = self._inputs.pump_voltage(stamp_ns, voltage)
        return None if reason is None else self._health.drop("pump_cmd", reason, now_ns)

    def add_external_force(self, stamp_ns: int, force: float, now_ns: int) -> str | None:
        """A known external force [N] (positive away from the surface).

        Returns None if accepted, else the drop reason. Ignored without an external stream.
        """
        reason = self._inputs.external_force(stamp_ns, force)
        return None if reason is None else self._health.drop("external_force", reason, now_ns)

    # -- the filter ------------------------------------------------------------------------
    def _inputs_ready(self, t_ns: int) -> bool:
        # the sample before this one: the last published, or for a late measurement (its
        # sample already published as a prediction) the last filtered
        previous = self._t_pub if self._t_pub is not None and self._t_pub < t_ns \
            else self._t_anchor
        return self._inputs.covers(t_ns, previous)

    def _filter(self, stamp: int, h: float, w: float) -> None:
        obs = self._obs
        if self._anchor is None:
            u = self._inputs.inputs_at(stamp)
            X0 = obs.prior(u)
            X0[:2] = (h, w)
            obs.reset(X0, u)
        else:
            n = round((stamp - self._t_anchor) / self._dt_ns)
            obs.restore(self._anchor)
            # Bridge a gap open loop on the model grid, at most max_predict_steps.
            first = max(1, n - self._cfg.max_predict_steps)
            if first > 1:  # the model has forgotten its state: nothing to gate against
                self._gate.reset()
            for j in range(first, n):
                obs.predict(self._inputs.inputs_at(self._t_anchor + j * self._dt_ns))
            self._health.n.predicted_steps += n - first
        u = self._inputs.inputs_at(stamp)
        known = self._inputs.known_force(stamp)
        X = self._gate.filter(obs, (h, w), u, stamp, known)
        self._anchor = obs.snapshot()
        self._t_anchor = stamp
        self._X_anchor = X
        self._health.filtered(bool(getattr(obs, "out_of_range", False)))
        push = self._inputs.push(u)
        band = self._band  # outside the identified voltages: not judged (outside_voltage)
        outside = self._health.out_of_range or (band is not None
                                                and not band[1] <= u[band[0]] <= band[2])
        if self._gate.kept:  # a refused sample is no evidence for or against the model
            self._health.mismatch = self.trust.on_update(X, push, obs.innovation, outside)

    def status(self, now_ns: int) -> Status:
        """Status at node time ``now_ns``: STALE without an accepted measurement for
        ``sensor_timeout``, else MISMATCH while the model check is in alarm, else DEGRADED
        (an input dropped within ``degraded_hold``, the last innovation above
        ``innovation_threshold``, or the last update out of the estimator's identified
        range), else OK."""
        if self._health.stale(now_ns, self._gate.blind_ns):
            return Status.STALE
        return self._health.quality(now_ns, self._obs.nis)

    def wall_status(self, now_ns: int, wall_ns: int) -> Status:
        """Status for diagnostics: STALE when no measurement was accepted for
        ``sensor_timeout`` of wall time (a frozen simulator stops its clock too), else
        :meth:`status` at node time ``now_ns``."""
        if self._health.wall_stale(wall_ns):
            return Status.STALE
        return self.status(now_ns)

    def _estimate(self, now_ns: int, stamp: int, X: ArrayLike, fresh: bool) -> Estimate:
        """An estimate to publish; a fresh one (a measurement of its own sample) is never
        STALE."""
        nis = self._obs.nis
        status = self._health.published(now_ns, fresh, nis, self._gate.blind_ns)
        ext = self._inputs.known_force(int(stamp))
        # steps since the last sample filtered (the gate's refused ones are predictions)
        steps = 0 if fresh else round((int(stamp) - self._t_anchor + self._gate.blind_ns)
                                      / self._dt_ns)
        # (the trust's arrays are new ones each update, never changed in place)
        std = self.trust.std if steps == 0 else self.trust.predicted_std(steps)
        check = self.trust.check
        est = Estimate(stamp_ns=int(stamp), X=np.array(X, dtype=float),
                       innovation=np.array(self._obs.innovation), nis=nis, status=status,
                       fresh=fresh, external_force=math.nan if ext is None else ext, std=std,
                       check=check.statistic / check.threshold if check.ready else 0.0)
        self._t_pub = int(stamp)
        self._last = est
        return est

    def poll(self, now_ns: int, wall_ns: int) -> list[Estimate]:
        """The estimates due now (oldest first), maybe none.

        Filters every queued measurement whose inputs are in (or whose wait exceeded
        ``input_timeout``), answers a queued unusable sample with its prediction, then, with
        nothing pending, publishes the open-loop prediction of each sample that the node
        clock has passed by a whole step.
        """
        out: list[Estimate] = []
        timeout_ns = self._cfg.input_timeout * 1e9
        while self._pending:
            stamp, h, w, wall, usable = self._pending[0]
            if self._t_anchor is not None and round((stamp - self._t_anchor)
                                                    / self._dt_ns) < 1:
                self._pending.popleft()  # under half a step after the last: superseded
                self._health.n.superseded += 1
                continue
            if not self._inputs_ready(stamp):
                if wall_ns - wall < timeout_ns:
                    break
                self._health.n.late_inputs += 1
            self._pending.popleft()
            if not usable:
                out += self._predictions(now_ns, through=stamp)
                continue
            self._filter(stamp, h, w)
            self._chain = None
            if self._t_pub is not None and stamp <= self._t_pub:
                # its sample went out as a prediction: the measured estimate follows as a
                # correction (a controller has answered that sample already and drops it)
                self._health.n.late_measurements += 1
                t_pub = self._t_pub
                out.append(self._estimate(now_ns, stamp, self._X_anchor, self._gate.fresh))
                self._t_pub = t_pub
                continue
            out.append(self._estimate(now_ns, stamp, self._X_anchor, self._gate.fresh))
        if not self._pending and self._anchor is not None:
            # the node clock on the samples' time base (they differ when the node does not
            # run on the source's sim time): the offset seen at the last accepted sample
            out += self._predictions(now_ns, through=now_ns - self._clock_offset - self._dt_ns)
        return out

    def _predictions(self, now_ns: int, through: int) -> list[Estimate]:
        """Open-loop estimates of the samples after the last published one, up to the one
        stamped ``through`` (at most ``max_predict_steps``), each once."""
        out = []
        for _ in range(self._cfg.max_predict_steps):
            t_next = self._t_pub + self._dt_ns
            if t_next > through + self._dt_ns // 2:
                break
            obs = self._obs
            if self._chain is None:  # from the last filtered sample up to the last published
                obs.restore(self._anchor)
                for j in range(1, round((self._t_pub - self._t_anchor) / self._dt_ns) + 1):
                    obs.predict(self._inputs.inputs_at(self._t_anchor + j * self._dt_ns))
            else:
                obs.restore(self._chain)
            X = obs.predict(self._inputs.inputs_at(t_next))
            self._chain = obs.snapshot()
            obs.restore(self._anchor)
            self._health.n.predicted_steps += 1
            out.append(self._estimate(now_ns, t_next, X, fresh=False))
        return out
