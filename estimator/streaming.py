"""Streaming optimal-slip estimators: the Python reference of the estimator FMUs' outputs.

:class:`StreamingEstimator` holds what every estimator FMU shares (the parameters and outputs of
docs/contracts.md "Estimator FMU interface" and the :class:`~estimator.inversion.ModelInversion` in front);
:class:`MLPEstimator` feeds the pairs to the ONNX MLP on onnxruntime; :class:`estimator.rls.RLSEstimator`
to the RLS baseline.

Three ways to drive one:

* FMU-exact: :meth:`~StreamingEstimator.communication_point` at each communication point (after setting
  ``v_meas``/``omega_meas``), then :meth:`~StreamingEstimator.do_step` with the applied torque; or
  :meth:`~StreamingEstimator.run_signals` over whole recorded signals;
* one sample at a time: :meth:`~StreamingEstimator.push` (t, v_meas, omega_meas, brake_torque_mean);
* pairs directly: :meth:`~StreamingEstimator.push_pair` (lambda, mu).

Outputs (attributes), updated at each taken sample:

* ``slip_meas``: lambda of the latest sample with usable inputs and v >= min_speed (first samples included);
* ``mu_meas``: mu of the latest pair;
* ``valid`` and ``status`` (``inversion.STATUS_*``): RLS: valid False after a sample with unusable inputs,
  True again at the next usable one (True at start). MLP: as the slip_estimator FMU: False at start, while
  the window fills, after unusable inputs, while an implausible pair (``inversion.classify_pair``) is in the
  window, once the fault score reaches ``FAULT_LATCH`` (latched) and while the wheel is locked; each change of
  ``valid`` is logged (at most one message per ``STATUS_LOG_INTERVAL`` s);
* ``slip_opt_hat``: ``fallback_slip_opt`` after an unusable sample and (MLP) while not valid, except while the
  wheel is locked (the last valid estimate is held), else the estimator's value clipped to
  [slip_opt_min, slip_opt_max]; held while v < min_speed;
* ``window_fill`` / ``window_full``: pairs in the window (MLP) or RLS updates done.
"""

from __future__ import annotations

import inspect
import logging
import math
from collections import deque
from pathlib import Path
from typing import Optional

import numpy as np

from optislip.common.vehicle import Vehicle

from . import inversion as inv
from .inversion import InversionSample, ModelInversion

log = logging.getLogger(__name__)
from .onnx_model import OnnxSlipModel, pad_partial_window
from .peak_tracking import PeakTracker


class StreamingEstimator:
    """Common part of the estimators: parameters, inversion, outputs. Subclasses implement ``_pair`` and
    ``_sample_without_pair``."""

    def __init__(self, vehicle: Vehicle = Vehicle(), *, sample_period: float = 1e-3, min_speed: float = 3.0,
                 fallback_slip_opt: float = 0.1, slip_opt_min: float = 0.02, slip_opt_max: float = 0.4,
                 derivative_tau: float = 0.0, brake_torque_continuous: bool = False):
        for name, value in (("fallback_slip_opt", fallback_slip_opt), ("slip_opt_min", slip_opt_min),
                            ("slip_opt_max", slip_opt_max)):
            if not isinstance(value, (int, float)) or not (0.0 <= value <= 1.0):
                raise ValueError(f"{name} must be a slip in [0, 1], got {value!r}")
        if slip_opt_min > slip_opt_max:
            raise ValueError(f"slip_opt_min = {slip_opt_min!r} must not exceed slip_opt_max = {slip_opt_max!r}")
        self.vehicle = vehicle
        self.fallback_slip_opt = float(fallback_slip_opt)
        self.slip_opt_min = float(slip_opt_min)
        self.slip_opt_max = float(slip_opt_max)
        self.inversion = ModelInversion(vehicle, sample_period=sample_period, min_speed=min_speed,
                                        derivative_tau=derivative_tau,
                                        brake_torque_continuous=brake_torque_continuous)
        self.reset()

    # -- state --------------------------------------------------------------------------------------------------
    def reset(self) -> None:
        """Back to the freshly instantiated state."""
        self.inversion.reset()
        self.slip_opt_hat = self.fallback_slip_opt
        self.slip_meas = 0.0
        self.mu_meas = 0.0
        self.valid = True
        self.status = inv.STATUS_ESTIMATING
        self._log_valid: Optional[bool] = None
        self._log_t = -math.inf
        self._log_suppressed = 0
        self._reset_estimator()

    def _set_validity(self, t: float, valid: bool, status: int) -> None:
        """Set ``valid`` and ``status``; log a change of ``valid`` (rate-limited as the FMU)."""
        self.valid, self.status = valid, status
        if valid == self._log_valid:
            return
        self._log_valid = valid
        if t - self._log_t >= inv.STATUS_LOG_INTERVAL:
            log.info("t = %.6g s: valid = %s, status %d (%s)%s", t, valid, status, inv.STATUS_TEXT[status],
                     f"; {self._log_suppressed} earlier change(s) not logged" if self._log_suppressed else "")
            self._log_t, self._log_suppressed = t, 0
        else:
            self._log_suppressed += 1

    def _fall_back(self, t: float, status: int) -> None:
        """Not valid (``status`` says why): the output falls back to ``fallback_slip_opt`` (the FMU's fall_back)."""
        self.slip_opt_hat = self.fallback_slip_opt
        self._set_validity(t, False, status)

    def _ok_status(self) -> int:
        return inv.STATUS_STEP_TOO_LONG if self.inversion.step_warned else inv.STATUS_ESTIMATING

    def _reset_estimator(self) -> None:
        raise NotImplementedError

    @property
    def window_fill(self) -> int:
        """Pairs in the window (MLP) / updates done (RLS)."""
        raise NotImplementedError

    @property
    def window_full(self) -> bool:
        """Whether the estimator produces its own estimate (not the fallback)."""
        raise NotImplementedError

    def clip(self, value: float) -> float:
        """``value`` limited to [slip_opt_min, slip_opt_max]; NaN gives the fallback."""
        if not math.isfinite(value):
            return self.fallback_slip_opt
        return min(max(value, self.slip_opt_min), self.slip_opt_max)

    # -- driving ----------------------------------------------------------------------------------------------
    def communication_point(self, t: float, v_meas: float, omega_meas: float, normal_force: float = 0.0) -> float:
        """FMU-exact: take the sample due at ``t`` (if any); returns ``slip_opt_hat``. ``normal_force`` 0: not
        connected (mass * g)."""
        s = self.inversion.communication_point(t, v_meas, omega_meas, normal_force)
        if s is not None:
            self._handle(s)
        return self.slip_opt_hat

    def do_step(self, h: float, brake_torque: float) -> None:
        """FMU-exact: the torque applied over the next ``h`` seconds (held), or the torque at this point
        (``brake_torque_continuous``: the point's sample is taken here)."""
        warned = self.inversion.step_warned
        s = self.inversion.do_step(h, brake_torque)
        if self.inversion.step_warned and not warned and self.valid:  # as the FMU: at the warning only
            self.status = inv.STATUS_STEP_TOO_LONG
        if s is not None:
            self._handle(s)

    def push(self, t: float, v_meas: float, omega_meas: float, brake_torque_mean: float,
             normal_force: float = 0.0) -> float:
        """One sample with the mean torque since the previous sample; returns ``slip_opt_hat``."""
        self._handle(self.inversion.push(t, v_meas, omega_meas, brake_torque_mean, normal_force))
        return self.slip_opt_hat

    def push_pair(self, lam: float, mu: float, t: float = 0.0, mu_torque: float | None = None,
                  normal_force: float = 0.0) -> float:
        """One (lambda, mu) pair directly (no inversion); returns ``slip_opt_hat``. ``mu_torque`` (Tw / (r N),
        for the plausibility checks) defaults to ``mu`` (wheel acceleration term negligible); ``normal_force``: the
        wheel's load the pair's mu was computed with (N; 0: not known, as the FMU's input not connected)."""
        lam, mu = float(lam), float(mu)
        if not (math.isfinite(lam) and math.isfinite(mu)):
            raise ValueError(f"push_pair needs finite lambda and mu, got {lam!r}, {mu!r}")
        self._handle(InversionSample("pair", float(t), lam=lam, mu=mu, mu_torque=mu if mu_torque is None else float(mu_torque),
                                     normal_force=float(normal_force)))
        return self.slip_opt_hat

    def _handle(self, s: InversionSample) -> None:
        if s.kind == "slow":
            self.status = inv.STATUS_BELOW_MIN_SPEED
            return
        if s.kind == "invalid":
            self._fall_back(s.t, inv.STATUS_INPUT_NOT_USABLE)
            return
        self.slip_meas = s.lam
        if s.kind == "first":
            self._sample_without_pair(s.t)
            return
        self.mu_meas = s.mu
        self._pair(s.lam, s.mu, s.t, s.mu_torque)

    def _pair(self, lam: float, mu: float, t: float, mu_torque: float) -> None:
        raise NotImplementedError

    def _sample_without_pair(self, t: float) -> None:
        raise NotImplementedError

    def run_signals(self, t: np.ndarray, v_meas: np.ndarray, omega_meas: np.ndarray,
                    brake_torque: np.ndarray, normal_force: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """FMU-exact run over signals at communication points (``brake_torque[k]`` applied over
        [t_k, t_{k+1}], or the torque at t_k with ``brake_torque_continuous``; ``normal_force`` None: not
        connected); returns the outputs at each communication point (arrays like ``t``)."""
        t = np.asarray(t, dtype=float)
        names = ("slip_opt_hat", "slip_meas", "mu_meas", "valid", "window_fill", "status")
        out = {n: np.empty(t.size, dtype=bool if n == "valid" else (np.int32 if n in ("window_fill", "status")
                                                                       else float))
               for n in names}
        for k in range(t.size):
            fn = 0.0 if normal_force is None else float(normal_force[k])
            self.communication_point(float(t[k]), float(v_meas[k]), float(omega_meas[k]), fn)
            out["slip_opt_hat"][k] = self.slip_opt_hat
            out["slip_meas"][k] = self.slip_meas
            out["mu_meas"][k] = self.mu_meas
            out["valid"][k] = self.valid
            out["window_fill"][k] = self.window_fill
            out["status"][k] = self.status
            if k + 1 < t.size:
                self.do_step(float(t[k + 1] - t[k]), float(brake_torque[k]))
        out["t"] = t.copy()
        return out


#: The estimator parameters (keyword arguments of StreamingEstimator, named as the FMU's parameters).
_PARAMETERS = frozenset(name for name, par in inspect.signature(StreamingEstimator.__init__).parameters.items()
                        if par.kind is inspect.Parameter.KEYWORD_ONLY)


def _fmu_start(name: str) -> float:
    """The start value of a slip_estimator FMU parameter (its model.toml)."""
    from optislip.fmu_sources import start_values

    return float(dict(start_values("slip_estimator"))[name])


class MLPEstimator(StreamingEstimator):
    """The paper's estimator: the last P pairs (oldest first, interleaved lambda, mu) through the ONNX MLP.

    Before the model's ``min_window_pairs`` pairs (P unless it was trained on partial windows; a partial window
    is padded as :func:`pad_partial_window`) have arrived the output is ``fallback_slip_opt``; from then on it
    is recomputed at every pair. ``model_path`` defaults to ``models.DEFAULT_MODEL``; P is the model's input width / 2.
    """

    def __init__(self, model_path: str | Path | None = None, vehicle: Vehicle = Vehicle(), *,
                 hold_slip_spread: float | None = None, output_tau: float | None = None,
                 peak_tracking: bool | None = None, probe_amplitude: float | None = None,
                 probe_frequency: float | None = None, tracking_tau: float | None = None,
                 onset_slip: float | None = None, **kwargs):
        if model_path is None:
            from optislip.models import DEFAULT_MODEL

            model_path = DEFAULT_MODEL
        self.model = OnnxSlipModel(model_path)
        self.window = self.model.window
        self._x = np.zeros((1, 2 * self.window), dtype=np.float32)
        for name, value in self.model.start_values.items():  # the defaults the model declares, as the FMU
            if name in _PARAMETERS:
                kwargs.setdefault(name, value)
        # as the FMU: the model's declared start value, else the slip_estimator FMU's own (model.toml)
        if hold_slip_spread is None:
            hold_slip_spread = float(self.model.start_values.get("hold_slip_spread",
                                                                 _fmu_start("hold_slip_spread")))
        if not (math.isfinite(hold_slip_spread) and 0.0 <= hold_slip_spread <= 1.0):
            raise ValueError(f"hold_slip_spread must be a slip spread in [0, 1], got {hold_slip_spread!r}")
        self.hold_slip_spread = float(hold_slip_spread)
        if output_tau is None:
            output_tau = float(self.model.start_values.get("output_tau", _fmu_start("output_tau")))
        if not (math.isfinite(output_tau) and 0.0 <= output_tau <= 10.0):
            raise ValueError(f"output_tau must be a time constant in [0, 10] s, got {output_tau!r}")
        self.output_tau = float(output_tau)
        tracking = {"probe_amplitude": probe_amplitude, "probe_frequency": probe_frequency,
                    "tracking_tau": tracking_tau, "onset_slip": onset_slip}
        for name, value in tracking.items():   # as the FMU: the model's declared start value, else model.toml's
            if value is None:
                tracking[name] = float(self.model.start_values.get(name, _fmu_start(name)))
        if peak_tracking is None:
            peak_tracking = bool(self.model.start_values.get("peak_tracking", _fmu_start("peak_tracking")))
        if not isinstance(peak_tracking, (bool, np.bool_)):
            raise ValueError(f"peak_tracking = {peak_tracking!r}: expected True or False")
        self.peak_tracking = bool(peak_tracking)
        self.tracker = PeakTracker(sample_period=kwargs.get("sample_period", 1e-3),
                                   slip_opt_min=kwargs.get("slip_opt_min", 0.02),
                                   slip_opt_max=kwargs.get("slip_opt_max", 0.4), **tracking)
        super().__init__(vehicle, **kwargs)

    def _reset_estimator(self) -> None:
        self.tracker.reset()
        self._load = 0.0
        self._load_warned = False
        self._pairs: deque[tuple[float, float]] = deque(maxlen=self.window)
        self.valid, self.status = False, inv.STATUS_FILLING
        self.plausibility = inv.PlausibilityMonitor()  # a bad pair blocks the estimate while it is in the window
        self._last_hat: Optional[float] = None

    @property
    def window_fill(self) -> int:
        return len(self._pairs)

    @property
    def window_full(self) -> bool:
        return len(self._pairs) == self.window

    def _sample_without_pair(self, t: float) -> None:
        pass

    def _window_static(self) -> bool:
        """A full window whose slips lie within ``hold_slip_spread`` (after an estimate): hold (as the FMU)."""
        if not (self.hold_slip_spread > 0.0) or len(self._pairs) < self.window or self._last_hat is None:
            return False
        lams = [p[0] for p in self._pairs]
        return max(lams) - min(lams) < self.hold_slip_spread

    def _handle(self, s: InversionSample) -> None:
        self._load = s.normal_force
        super()._handle(s)
        if s.kind == "invalid":
            self.tracker.interrupt()
        elif s.kind == "slow" and self.peak_tracking and self.tracker.have_c:
            self.slip_opt_hat = self.tracker.held()   # as the FMU: the centre, not a probe's peak

    def _pair(self, lam: float, mu: float, t: float, mu_torque: float) -> None:
        self._network_pair(lam, mu, t, mu_torque)
        if self.peak_tracking and not self._locked:   # the FMU's order: the network, then the tracker
            if self._load <= 0.0:   # not connected: a varying load would read as friction moving with the slip
                if not self._load_warned:
                    self._load_warned = True
                    log.warning("t = %.6g s: peak_tracking needs the wheel's load: normal_force is not connected, "
                                "so the network's estimate is output untracked", t)
                self.tracker.interrupt()
            elif self.valid:
                self.slip_opt_hat = self.tracker.pair(lam, mu, self.slip_opt_hat, t)
            else:
                self.tracker.interrupt()

    def _network_pair(self, lam: float, mu: float, t: float, mu_torque: float) -> None:
        cls = inv.classify_pair(lam, mu, mu_torque, self._pairs)
        self._locked = cls == inv.STATUS_WHEEL_LOCKED
        if self._locked:  # no information on lambda*: hold, the window stays as it is
            fault = self.plausibility.fault
            if fault != inv.STATUS_ESTIMATING:
                self._fall_back(t, fault)
            else:
                self.slip_opt_hat = self.fallback_slip_opt if self._last_hat is None else self._last_hat
                self._set_validity(t, False, inv.STATUS_WHEEL_LOCKED)
            if self.peak_tracking:
                self.tracker.lock()
                if self.tracker.have_c and fault == inv.STATUS_ESTIMATING:
                    self.slip_opt_hat = self.tracker.c   # the tracked centre, backed off and unprobed (as the FMU)
            return
        self.plausibility.note(t, cls, lam, mu, self.window, self.fallback_slip_opt)
        self._pairs.append((lam, mu))
        blocked = self.plausibility.blocked()
        if blocked is not None:
            self._fall_back(t, blocked)
            return
        if len(self._pairs) < self.model.min_window_pairs:
            self._fall_back(t, inv.STATUS_FILLING)
            return
        if self._window_static():
            self.slip_opt_hat = self._last_hat
            self._set_validity(t, True, inv.STATUS_STEP_TOO_LONG if self.inversion.step_warned
                               else inv.STATUS_HELD_STATIC)
            return
        self._x[0, :] = pad_partial_window(np.asarray(self._pairs), self.window).astype(np.float32).reshape(-1)
        y = float(self.model.predict(self._x)[0])
        if not math.isfinite(y):
            self._fall_back(t, inv.STATUS_IMPLAUSIBLE_FRICTION)
            return
        y = self.clip(y)
        if self.output_tau > 0.0 and self._last_hat is not None:   # the FMU's low-pass over samples
            dt = self.inversion.sample_period
            y = self._last_hat + dt / (self.output_tau + dt) * (y - self._last_hat)
        self.slip_opt_hat = y
        self._last_hat = self.slip_opt_hat
        self._set_validity(t, True, self._ok_status())
