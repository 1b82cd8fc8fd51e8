"""JSBSim as the airframe of a landing rollout: the aircraft, its aerodynamics, engines, spoilers and gear,
with the braked main gears' own friction switched off and one external force per braked gear instead.

A copy of a bundled aircraft (the name is whitelisted in :data:`AIRCRAFT`; never a path from outside) is
written at run time into a temporary folder with ElementTree: the network ``<input>``/``<output>`` sockets
are removed, the braked main gears get ``rolling_friction`` 0 and ``brake_group`` NONE, and one
``<external_reactions>`` force per braked gear is added. Each step the force's ground-parallel direction
(the gear's heading projected on the runway, against the sign of the contact point's rolling velocity) and
its point of application (the compressed contact point) are set from JSBSim's state before the step, the
magnitude from the caller (a force set before a step acts in that step).

Start: a ground trim at the touchdown speed, then a re-initialisation at the trimmed attitude and height
with a ground-parallel velocity (the trim keeps the body-axis velocity: the aircraft would climb).

``python -m optislip.cosim.airframe [737|A320]`` prints the physics checks (docs/aircraft.md).
"""

from __future__ import annotations

import math
import os
import shutil
import tempfile
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType
from typing import Any, Mapping, NamedTuple, Sequence

__all__ = ["AIRCRAFT", "AIRCRAFT_EXTRA_HINT", "AircraftSpec", "AirframeConfig", "Airframe", "GearState",
           "brake_coefficient", "config_problems", "require_jsbsim", "LBF", "FT"]

AIRCRAFT_EXTRA_HINT = "pip install 'optislip[aircraft]'"
#: Newtons per pound-force, metres per foot (JSBSim works in lbf, ft, slug).
LBF = 4.4482216152605
FT = 0.3048
KG_PER_LB = 0.45359237
#: Throttle with the reversers deployed (reverse thrust on): the engines spool up to part power.
REVERSE_THROTTLE = 0.6
#: Share of the engine's thrust the deployed reversers turn backwards (cascade reversers: about half);
#: JSBSim's thruster scales its thrust by cos(reverser angle).
REVERSE_EFFICIENCY = 0.5
#: Latitude of the runway (deg): there JSBSim's gravity (WGS84, with the Earth's rotation) is the standard
#: 9.80665 m/s2 of ``inertia/weight-lbs`` within 0.01 % (at the equator it is 0.27 % less).
RUNWAY_LATITUDE = 45.0


@dataclass(frozen=True)
class AircraftSpec:
    """A bundled JSBSim aircraft we support: its folder and file under the package's ``aircraft/``."""

    name: str
    folder: str
    file: str
    description: str = ""


#: The whitelist of bundled aircraft (the only names a scenario may give).
AIRCRAFT: Mapping[str, AircraftSpec] = MappingProxyType({
    "737": AircraftSpec("737", "737", "737.xml", "Boeing 737 (JSBSim's bundled model, two CFM56)"),
    "A320": AircraftSpec("A320", "A320", "A320.xml", "Airbus A320 (JSBSim's bundled model, two CFM56-5)"),
})


class MissingAircraftExtraError(ValueError):
    """JSBSim is not installed (the message names the extra)."""


def require_jsbsim() -> Any:
    """The ``jsbsim`` module; :class:`MissingAircraftExtraError` (one line naming the extra) without it."""
    try:
        import jsbsim
    except ImportError:
        raise MissingAircraftExtraError(f"aircraft rollouts need JSBSim, which is not installed; install the"
                                        f" aircraft extra: {AIRCRAFT_EXTRA_HINT}") from None
    return jsbsim


@dataclass(frozen=True)
class AirframeConfig:
    """One landing: the aircraft, its landing weight (kg; None keeps the model's empty weight + fuel), the
    touchdown ground speed (m/s), flaps (0-1), spoilers/speedbrakes (0-1), reverse thrust, the step (s),
    the runway heading (deg) and the nose-wheel steering gains that hold it (rad per rad, per rad/s)."""

    model: str = "737"
    landing_weight: float | None = None
    touchdown_speed: float = 70.0
    flaps: float = 1.0
    spoilers: float = 1.0
    reverse_thrust: bool = False
    step: float = 1e-3
    heading: float = 0.0
    steer_gain: float = 20.0
    steer_rate_gain: float = 5.0


def config_problems(cfg: AirframeConfig, prefix: str = "aircraft") -> list[str]:
    """Readable problems of ``cfg`` (empty when it is valid); each names the key and what was expected."""
    out: list[str] = []
    if cfg.model not in AIRCRAFT:
        out.append(f"{prefix}.model: expected one of {', '.join(AIRCRAFT)}, got {cfg.model!r}")

    def number(key: str, lo: float, hi: float, allow_none: bool = False) -> None:
        value = getattr(cfg, key)
        if value is None and allow_none:
            return
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) \
                or not lo <= value <= hi:
            out.append(f"{prefix}.{key}: expected a finite number in [{lo:g}, {hi:g}], got {value!r}")

    number("landing_weight", 1000.0, 1.0e6, allow_none=True)
    number("touchdown_speed", 1.5, 150.0)
    number("flaps", 0.0, 1.0)
    number("spoilers", 0.0, 1.0)
    number("step", 1e-4, 0.02)
    number("heading", 0.0, 360.0)
    number("steer_gain", 0.0, 1e3)
    number("steer_rate_gain", 0.0, 1e3)
    if not isinstance(cfg.reverse_thrust, bool):
        out.append(f"{prefix}.reverse_thrust: expected true or false, got {cfg.reverse_thrust!r}")
    return out


class GearState(NamedTuple):
    """One braked gear after a step: the contact point's rolling ground speed ``v_ground`` (m/s, along the
    gear's heading), the ground-normal force ``normal_force`` (N, >= 0) and the compressed contact point
    (structural frame, m)."""

    name: str
    v_ground: float
    normal_force: float
    contact: tuple[float, float, float]


_new_tuple = tuple.__new__  # a GearState without NamedTuple's Python-level __new__ (hot path)


def _float_text(value: float) -> str:
    return repr(float(value))


def _package_root() -> Path:
    jsbsim = require_jsbsim()
    return Path(jsbsim.__file__).resolve().parent


def brake_coefficient(model: str, pedal: float = 1.0) -> dict[str, float]:
    """JSBSim's own brake coefficient per braked main gear at ``pedal``: rolling + pedal (static - rolling)
    (FGLGear), read from the bundled file: ``{gear name: coefficient}``."""
    spec = AIRCRAFT[model]
    root = ET.parse(_package_root() / "aircraft" / spec.folder / spec.file).getroot()
    out = {}
    for c in root.find("ground_reactions").findall("contact"):  # type: ignore[union-attr]
        if (c.findtext("brake_group") or "").strip().upper() in ("LEFT", "RIGHT"):
            rolling = float(c.findtext("rolling_friction") or 0.0)
            static = float(c.findtext("static_friction") or 0.0)
            out[c.get("name", "")] = rolling + pedal * (static - rolling)
    return out


def write_aircraft_copy(model: str, folder: Path, *, stock_brakes: bool, landing_weight: float | None) -> list[str]:
    """Write the edited copy of bundled ``model`` under ``folder/aircraft/<model>/`` (see the module
    docstring); returns the names of the braked main gears (brake group LEFT or RIGHT), left first."""
    spec = AIRCRAFT[model]  # KeyError for a name outside the whitelist: callers validate first
    tree = ET.parse(_package_root() / "aircraft" / spec.folder / spec.file)
    root = tree.getroot()
    for tag in ("input", "output"):  # telnet / UDP sockets and file outputs
        for e in root.findall(tag):
            root.remove(e)
    braked: list[tuple[str, str]] = []
    ground = root.find("ground_reactions")
    if ground is None:
        raise ValueError(f"aircraft {model}: no ground_reactions")
    for c in ground.findall("contact"):
        group = (c.findtext("brake_group") or "").strip().upper()
        if group not in ("LEFT", "RIGHT"):
            continue
        braked.append((group, c.get("name", f"gear{len(braked)}")))
        if not stock_brakes:
            for tag, text in (("rolling_friction", "0"), ("brake_group", "NONE")):
                el = c.find(tag)
                if el is None:
                    el = ET.SubElement(c, tag)
                el.text = text
    braked.sort(key=lambda b: b[0] != "LEFT")
    if len(braked) != 2:
        raise ValueError(f"aircraft {model}: expected one LEFT and one RIGHT braked gear, found {braked}")
    if not stock_brakes:
        ext = root.find("external_reactions")
        if ext is None:
            ext = ET.SubElement(root, "external_reactions")
        for k in range(len(braked)):
            force = ET.SubElement(ext, "force", name=f"optislip_brake{k}", frame="LOCAL", unit="LBS")
            loc = ET.SubElement(force, "location", unit="IN")
            for axis in "xyz":
                ET.SubElement(loc, axis).text = "0"
            direction = ET.SubElement(force, "direction")
            for axis, v in zip("xyz", ("-1", "0", "0")):
                ET.SubElement(direction, axis).text = v
    if landing_weight is not None:
        mb = root.find("mass_balance")
        if mb is None:
            raise ValueError(f"aircraft {model}: no mass_balance")
        empty = float(mb.findtext("emptywt") or 0.0)
        fuel = sum(float(t.findtext("contents") or 0.0)
                   for t in root.find("propulsion").findall("tank"))  # type: ignore[union-attr]
        payload_lb = landing_weight / KG_PER_LB - empty - fuel
        if payload_lb < 0:
            raise ValueError(f"aircraft.landing_weight = {landing_weight:g} kg: expected at least the model's empty"
                             f" weight and fuel, {(empty + fuel) * KG_PER_LB:.0f} kg")
        cg = mb.find("location")
        pm = ET.SubElement(mb, "pointmass", name="optislip_payload")
        ET.SubElement(pm, "weight", unit="LBS").text = _float_text(payload_lb)
        loc = ET.SubElement(pm, "location", unit=(cg.get("unit", "IN") if cg is not None else "IN"))
        for axis in "xyz":
            ET.SubElement(loc, axis).text = _float_text(float(cg.findtext(axis) or 0.0) if cg is not None else 0.0)
    out = folder / "aircraft" / spec.folder
    out.mkdir(parents=True, exist_ok=True)
    tree.write(out / spec.file, encoding="utf-8", xml_declaration=True)
    return [name for _, name in braked]


class Airframe:
    """A JSBSim aircraft on the runway at touchdown (see the module docstring).

    ``brakes``: ``"external"`` (default: the braked gears are braked by :meth:`step`'s forces) or
    ``"stock"`` (JSBSim's own brakes at ``pedal``; :meth:`step` takes no forces).
    """

    def __init__(self, config: AirframeConfig, *, brakes: str = "external", pedal: float = 1.0) -> None:
        problems = config_problems(config)
        if brakes not in ("external", "stock"):
            problems.append(f"brakes: expected external or stock, got {brakes!r}")
        if problems:
            raise ValueError("invalid airframe: " + "; ".join(problems))
        jsbsim = require_jsbsim()
        self.config = config
        self.brakes = brakes
        self._dir = Path(tempfile.mkdtemp(prefix="optislip-jsbsim-"))
        try:
            self.gear_names = write_aircraft_copy(config.model, self._dir, stock_brakes=brakes == "stock",
                                                  landing_weight=config.landing_weight)
            pkg = _package_root()
            previous = os.environ.get("JSBSIM_DEBUG")
            os.environ["JSBSIM_DEBUG"] = "0"  # no banner, no echo of the files
            try:
                fdm = jsbsim.FGFDMExec(str(self._dir), None)
            finally:
                if previous is None:
                    os.environ.pop("JSBSIM_DEBUG", None)
                else:
                    os.environ["JSBSIM_DEBUG"] = previous
            fdm.set_debug_level(0)
            if not fdm.load_model_with_paths(AIRCRAFT[config.model].folder, str(self._dir / "aircraft"),
                                             str(pkg / "engine"), str(pkg / "systems")):
                raise RuntimeError(f"JSBSim could not load aircraft {config.model}")
        except BaseException:
            shutil.rmtree(self._dir, ignore_errors=True)
            raise
        self.fdm = fdm
        fdm.set_dt(config.step)
        self._pm = fdm.get_property_manager()
        gr = fdm.get_ground_reactions()
        # gear unit index of each braked gear (units keep the file's contact order)
        root = ET.parse(self._dir / "aircraft" / AIRCRAFT[config.model].folder / AIRCRAFT[config.model].file).getroot()
        ground = root.find("ground_reactions")
        contacts = [c.get("name", "") for c in ground.findall("contact")] if ground is not None else []
        self.gear_index = [contacts.index(n) for n in self.gear_names]
        self.n_units = gr.get_num_gear_units()
        self._units = [gr.get_gear_unit(i) for i in range(self.n_units)]
        self._start(pedal)

    # ------------------------------------------------------------------------------------------------
    def node(self, name: str) -> Any:
        """JSBSim's property node ``name`` (KeyError naming it when there is none)."""
        n = self._pm.get_node(name, False)
        if n is None:
            raise KeyError(f"JSBSim has no property {name!r}")
        return n

    def _start(self, pedal: float) -> None:
        cfg, fdm = self.config, self.fdm
        v0 = cfg.touchdown_speed / FT
        ic = {"ic/h-agl-ft": 8.0, "ic/terrain-elevation-ft": 0.0, "ic/lat-geod-deg": RUNWAY_LATITUDE,
              "ic/long-gc-deg": 0.0,
              "ic/psi-true-deg": cfg.heading, "ic/theta-deg": 0.0, "ic/phi-deg": 0.0,
              "ic/u-fps": v0, "ic/v-fps": 0.0, "ic/w-fps": 0.0}
        for k, v in ic.items():
            fdm[k] = v
        fdm["gear/gear-cmd-norm"] = 1.0
        fdm["fcs/flap-cmd-norm"] = cfg.flaps
        fdm["fcs/speedbrake-cmd-norm"] = cfg.spoilers
        fdm["propulsion/set-running"] = -1
        n_eng = int(fdm["propulsion/num-engines"]) if self._pm.hasNode("propulsion/num-engines") else 2
        self._engines = n_eng
        for i in range(n_eng):
            fdm[f"fcs/throttle-cmd-norm[{i}]"] = 0.0
        fdm.run_ic()
        fdm.do_trim(2)  # ground trim: attitude and height on the gear
        theta, phi, h = fdm["attitude/theta-deg"], fdm["attitude/phi-deg"], fdm["position/h-agl-ft"]
        # re-initialise at the trimmed attitude with a ground-parallel velocity (the trim keeps u, w: it climbs)
        psi = math.radians(cfg.heading)
        for k, v in {"ic/theta-deg": theta, "ic/phi-deg": phi, "ic/h-agl-ft": h, "ic/vn-fps": v0 * math.cos(psi),
                     "ic/ve-fps": v0 * math.sin(psi), "ic/vd-fps": 0.0, "ic/p-rad_sec": 0.0, "ic/q-rad_sec": 0.0,
                     "ic/r-rad_sec": 0.0}.items():
            fdm[k] = v
        fdm.run_ic()
        if cfg.reverse_thrust:
            for i in range(n_eng):
                fdm[f"propulsion/engine[{i}]/reverser-angle-rad"] = math.acos(-REVERSE_EFFICIENCY)
                fdm[f"fcs/throttle-cmd-norm[{i}]"] = REVERSE_THROTTLE
        if self.brakes == "stock":
            fdm["fcs/left-brake-cmd-norm"] = pedal
            fdm["fcs/right-brake-cmd-norm"] = pedal
        N = self.node
        self._att = (N("attitude/theta-rad"), N("attitude/phi-rad"), N("attitude/psi-rad"))
        self._r = N("velocities/r-rad_sec")
        self._steer = N("fcs/steer-cmd-norm")
        self._vg = N("velocities/vg-fps")
        self._dist = N("position/distance-from-start-mag-mt")
        self._x0 = self._dist.get_double_value()
        self._t0 = fdm.get_sim_time()
        # Per gear, bound methods only (the step is on the hot path): the contact point's x and y (structural,
        # fixed for a BOGEY gear without orientation) are set once; z follows the compression each step.
        self._gear_nodes = []
        for k, i in enumerate(self.gear_index):
            unit = self._units[i]
            gx = N(f"gear/unit[{i}]/x-position").get_double_value()
            gy = N(f"gear/unit[{i}]/y-position").get_double_value()
            gz = N(f"gear/unit[{i}]/z-position").get_double_value()
            setters: tuple = ()
            if self.brakes == "external":
                ext = {p: N(f"external_reactions/optislip_brake{k}/{p}") for p in
                       ("x", "y", "z", "magnitude", "location-x-in", "location-y-in", "location-z-in")}
                ext["location-x-in"].set_double_value(gx)
                ext["location-y-in"].set_double_value(gy)
                ext["z"].set_double_value(0.0)
                setters = tuple(ext[p].set_double_value for p in ("x", "y", "magnitude", "location-z-in"))
            self._gear_nodes.append((unit.get_body_x_force, unit.get_body_y_force, unit.get_body_z_force,
                                     N(f"gear/unit[{i}]/wheel-speed-fps").get_double_value,
                                     N(f"gear/unit[{i}]/compression-ft").get_double_value, gx, gy, gz, setters))
        self._get_theta, self._get_phi, self._get_psi = (n.get_double_value for n in self._att)
        self._get_r, self._set_steer, self._run = self._r.get_double_value, self._steer.set_double_value, fdm.run
        self._psi_ref = math.radians(cfg.heading)
        self._external = self.brakes == "external"
        self._k_psi, self._k_r = cfg.steer_gain, cfg.steer_rate_gain
        self._steer_on = bool(cfg.steer_gain or cfg.steer_rate_gain)
        self.states = self._read()

    # ------------------------------------------------------------------------------------------------
    def ground_normal(self, unit: Any) -> float:
        """The ground-normal force of gear ``unit`` (lbf, >= 0 on the ground): its force on the airframe
        projected on the local vertical (the runway is level)."""
        th, ph = self._get_theta(), self._get_phi()
        st, ct, sp, cp = math.sin(th), math.cos(th), math.sin(ph), math.cos(ph)
        return st * unit.get_body_x_force() - sp * ct * unit.get_body_y_force() - cp * ct * unit.get_body_z_force()

    def _read(self) -> list[GearState]:
        th, ph = self._get_theta(), self._get_phi()
        st, spct, cpct = math.sin(th), math.sin(ph) * math.cos(th), math.cos(ph) * math.cos(th)
        out = []
        raw = []
        for name, (fx, fy, fz, ws, gc, gx, gy, gz, _) in zip(self.gear_names, self._gear_nodes):
            fn = st * fx() - spct * fy() - cpct * fz()
            v = ws()
            z_in = gz + 12.0 * gc()  # compressed along body z (BOGEY): the point FGLGear's force acts at
            raw.append((v, z_in))
            out.append(_new_tuple(GearState, (name, v * FT, fn * LBF if fn > 0.0 else 0.0,
                                              (gx * 0.0254, gy * 0.0254, z_in * 0.0254))))
        self._raw = raw  # rolling speed (ft/s) and contact z (in) of the state the next step starts from
        return out

    def step(self, forces: Sequence[float] = ()) -> list[GearState]:
        """One JSBSim step with ``forces[k]`` (N, retarding positive) on braked gear k, applied parallel to
        the runway against the contact point's rolling velocity at the compressed contact point; returns
        the braked gears' states after the step."""
        psi = self._get_psi()
        if self._external:
            if len(forces) != len(self._gear_nodes):
                raise ValueError(f"step: expected {len(self._gear_nodes)} forces, got {len(forces)}")
            cs, ss = math.cos(psi), math.sin(psi)
            for f, (v, z_in), node in zip(forces, self._raw, self._gear_nodes):
                set_x, set_y, set_mag, set_z = node[8]
                sg = 1.0 if v > 0.0 else -1.0 if v < 0.0 else 0.0
                set_x(-sg * cs)
                set_y(-sg * ss)
                set_mag(f / LBF)
                set_z(z_in)
        if self._steer_on:  # nose-wheel steering holds the runway heading
            err = math.remainder(psi - self._psi_ref, 2.0 * math.pi)
            cmd = -self._k_psi * err - self._k_r * self._get_r()
            self._set_steer(-1.0 if cmd < -1.0 else 1.0 if cmd > 1.0 else cmd)
        self._run()
        self.states = self._read()
        return self.states

    # ------------------------------------------------------------------------------------------------
    @property
    def time(self) -> float:
        """Seconds since touchdown."""
        return self.fdm.get_sim_time() - self._t0

    @property
    def speed(self) -> float:
        """Ground speed of the aircraft (m/s)."""
        return self._vg.get_double_value() * FT

    @property
    def distance(self) -> float:
        """Distance travelled since touchdown (m)."""
        return self._dist.get_double_value() - self._x0

    def normal_force_sum(self) -> float:
        """Ground-normal forces summed over every gear unit (N)."""
        return sum(self.ground_normal(u) for u in self._units) * LBF

    def weight_minus_lift(self) -> float:
        """``inertia/weight-lbs`` - ``forces/fwz-aero-lbs`` (the lift), in N."""
        return (self.fdm["inertia/weight-lbs"] - self.fdm["forces/fwz-aero-lbs"]) * LBF

    def close(self) -> None:
        """Remove the temporary aircraft copy."""
        shutil.rmtree(self._dir, ignore_errors=True)

    def __enter__(self) -> "Airframe":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# --------------------------------------------------------------------------------------------------------
# The physics checks against JSBSim itself (tests/test_airframe.py, docs/aircraft.md)


@dataclass(frozen=True)
class Rollout:
    """A rollout to ``stop_speed``: time (s), distance (m), steps, and the normal-force check samples."""

    time: float
    distance: float
    steps: int
    normal_sum: tuple[float, ...] = ()
    weight_minus_lift: tuple[float, ...] = ()


def rollout(config: AirframeConfig, *, brakes: str, mu: float | Mapping[str, float] | None = None,
            stop_speed: float = 1.0, t_max: float = 120.0, sample_normals: bool = False) -> Rollout:
    """A rollout with JSBSim's ``stock`` brakes at full pedal, or ``external`` forces mu Fn per braked gear
    (``mu`` a number or ``{gear name: mu}``), to ``stop_speed`` (m/s)."""
    with Airframe(config, brakes=brakes) as af:
        mus = [0.0] * len(af.gear_names)
        if brakes == "external":
            mus = [float(mu[n]) if isinstance(mu, Mapping) else float(mu or 0.0) for n in af.gear_names]
        kmax = int(round(t_max / config.step))
        ns: list[float] = []
        wl: list[float] = []
        k = 0
        states = af.states
        while af.speed >= stop_speed and k < kmax:
            states = af.step([m * s.normal_force for m, s in zip(mus, states)] if brakes == "external" else ())
            k += 1
            if sample_normals:
                ns.append(af.normal_force_sum())
                wl.append(af.weight_minus_lift())
        return Rollout(af.time, af.distance, k, tuple(ns), tuple(wl))


def at_rest_normal_check(model: str = "737", seconds: float = 5.0) -> tuple[float, float]:
    """(sum of ground-normal forces, weight) in N after ``seconds`` at rest with the stock brakes held."""
    cfg = AirframeConfig(model=model, touchdown_speed=1.5, spoilers=0.0, flaps=0.0)
    with Airframe(cfg, brakes="stock") as af:
        for _ in range(int(round(seconds / cfg.step))):
            af.step()
        return af.normal_force_sum(), af.weight_minus_lift()


def moving_mean_errors(normal_sum: Sequence[float], weight_minus_lift: Sequence[float], window: int) -> list[float]:
    """Relative errors of consecutive ``window``-sample means of the normal-force sum against weight - lift."""
    out = []
    for i in range(0, len(normal_sum) - window + 1, window):
        a = sum(normal_sum[i:i + window]) / window
        b = sum(weight_minus_lift[i:i + window]) / window
        out.append(abs(a - b) / abs(b))
    return out


def physics_checks(model: str = "737", touchdown_speed: float = 70.0) -> dict[str, float]:
    """The acceptance checks of docs/aircraft.md as numbers (relative errors)."""
    cfg = AirframeConfig(model=model, touchdown_speed=touchdown_speed)
    stock = rollout(cfg, brakes="stock")
    fixed = rollout(cfg, brakes="external", mu=brake_coefficient(model), sample_normals=True)
    errs = moving_mean_errors(fixed.normal_sum, fixed.weight_minus_lift, int(round(0.5 / cfg.step)))
    ns, w = at_rest_normal_check(model)
    return {"stock_distance_m": stock.distance, "stock_time_s": stock.time, "fixed_mu_distance_m": fixed.distance,
            "fixed_mu_time_s": fixed.time, "distance_error": fixed.distance / stock.distance - 1.0,
            "time_error": fixed.time / stock.time - 1.0, "normal_error_at_rest": ns / w - 1.0,
            "normal_error_moving_max": max(errs)}


def main(argv: Sequence[str] | None = None) -> int:
    """Print the physics checks for the aircraft named on the command line (default: all)."""
    import sys

    names = list(argv if argv is not None else sys.argv[1:]) or list(AIRCRAFT)
    bad = [n for n in names if n not in AIRCRAFT]
    if bad:
        print(f"unknown aircraft {bad}: expected some of {', '.join(AIRCRAFT)}", file=sys.stderr)
        return 2
    for name in names:
        r = physics_checks(name)
        print(f"{name}: stock brakes {r['stock_distance_m']:.2f} m in {r['stock_time_s']:.3f} s; fixed mu"
              f" {r['fixed_mu_distance_m']:.2f} m in {r['fixed_mu_time_s']:.3f} s; distance {r['distance_error']:+.4%},"
              f" time {r['time_error']:+.4%}; normal force at rest {r['normal_error_at_rest']:+.4%}, 0.5 s means"
              f" max {r['normal_error_moving_max']:.3%}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
