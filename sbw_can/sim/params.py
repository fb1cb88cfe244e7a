"""Vehicle parameters and design settings, read from the bundled TOML files."""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, fields
from importlib import resources
from pathlib import Path

G_M_S2 = 9.80665


@dataclass(frozen=True)
class VehicleParams:
    """Parameters of eq. (1)-(4), SI units (see data/corvette_c5.toml for sources)."""

    m_kg: float
    a_m: float
    b_m: float
    Iz_kg_m2: float
    C_af_N_rad: float
    C_ar_N_rad: float
    t_p_m: float
    t_m_m: float
    J_w_kg_m2: float
    b_w_N_m_s_rad: float
    r_s: float
    r_p: float
    r_g: float
    eta: float
    k_m_N_m_A: float
    v_min_m_s: float
    v_max_m_s: float
    # Road-wheel torque per N m of the driver's column torque: the column's ratio (r_s for
    # a rigid column and rack) on a car with electric power steering, 0 on steer-by-wire
    # (no mechanical link). Nonzero makes the driver's torque the model's second input.
    r_c: float = 0.0
    # The torsion bar's stiffness (the core takes its twist out of a column sensor's angle)
    # and the EPS truth plant's boost curve (sbw_can.sim.eps); 0 on steer-by-wire.
    k_tb_N_m_rad: float = 0.0
    boost0: float = 0.0
    boost_v_m_s: float = 0.0

    @property
    def wheelbase_m(self) -> float:
        return self.a_m + self.b_m

    @property
    def torque_per_amp_N_m_A(self) -> float:
        """Road-wheel torque per motor ampere, r_s r_p r_g eta k_m (eq. (1))."""
        return self.r_s * self.r_p * self.r_g * self.eta * self.k_m_N_m_A

    @property
    def twist_rad_per_N_m(self) -> float:
        """The torsion bar's twist per N m of the driver's torque, at the road wheels,
        1 / (k_tb r_c): what a column sensor above the bar reads beyond them (0: no bar)."""
        return 1.0 / (self.k_tb_N_m_rad * self.r_c) if self.r_c > 0 and self.k_tb_N_m_rad > 0 else 0.0

    @property
    def C3_N_m_rad(self) -> float:
        """C_3 = (t_p + t_m) C_af of eq. (4)."""
        return (self.t_p_m + self.t_m_m) * self.C_af_N_rad

    @property
    def understeer_rad_m_s2(self) -> float:
        """Understeer gradient K = m/L (b/C_af - a/C_ar), rad per m/s^2."""
        return self.m_kg / self.wheelbase_m * (self.b_m / self.C_af_N_rad - self.a_m / self.C_ar_N_rad)

    def scaled(self, **factors: float) -> VehicleParams:
        """A copy with named parameters multiplied by the given factors."""
        values = {f.name: getattr(self, f.name) for f in fields(self)}
        for name, factor in factors.items():
            if name not in values:
                raise KeyError(f"no vehicle parameter {name!r}")
            values[name] *= factor
        return VehicleParams(**values)


# the EPS parameters: absent (0) on a steer-by-wire vehicle
OPTIONAL = ("r_c", "k_tb_N_m_rad", "boost0", "boost_v_m_s")


def _read_toml(path: Path | None, default: str) -> dict:
    if path is None:
        return tomllib.loads(resources.files("sbw_can").joinpath("data", default).read_text())
    try:
        return tomllib.loads(Path(path).read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise ValueError(f"cannot read {path}: {exc}") from exc


# The bundled parameter files by vehicle kind: the paper's steer-by-wire Corvette, and a
# sedan with electric power steering (the EPS truth plant's, sbw_can.sim.eps)
BUNDLED_VEHICLES = {"sbw": "corvette_c5.toml", "eps": "eps_sedan.toml"}


def bundled_vehicle_path(kind: str) -> Path:
    """The bundled parameter file of a vehicle kind (BUNDLED_VEHICLES)."""
    if kind not in BUNDLED_VEHICLES:
        raise ValueError(f"unknown vehicle kind {kind!r}; one of {', '.join(BUNDLED_VEHICLES)}")
    return Path(str(resources.files("sbw_can").joinpath("data", BUNDLED_VEHICLES[kind])))


def load_vehicle(path: Path | None = None) -> VehicleParams:
    """Load vehicle parameters; `path=None` reads the bundled Corvette C5 file."""
    raw = _read_toml(path, "corvette_c5.toml")
    flat: dict[str, float] = {}
    for section in SECTIONS:
        flat.update(raw.get(section, {}))
    names = {f.name for f in fields(VehicleParams)}
    missing = names - flat.keys() - set(OPTIONAL)
    unknown = flat.keys() - names
    if missing or unknown:
        raise ValueError(f"vehicle file: missing {sorted(missing)}, unknown {sorted(unknown)}")
    bad = [
        k for k, v in flat.items()
        if not isinstance(v, int | float) or isinstance(v, bool) or not (v >= 0 if k in OPTIONAL else v > 0)
    ]  # fmt: skip
    if bad:
        raise ValueError(
            f"vehicle file: parameters must be positive numbers ({', '.join(OPTIONAL)}: >= 0): {bad}"
        )
    return VehicleParams(**{k: float(v) for k, v in flat.items()})


# a vehicle file's sections and the parameters each holds (load_vehicle reads them flat)
SECTIONS = {
    "vehicle": ("m_kg", "a_m", "b_m", "Iz_kg_m2", "C_af_N_rad", "C_ar_N_rad", "t_p_m", "t_m_m"),
    "steering": ("J_w_kg_m2", "b_w_N_m_s_rad", "r_s", "r_p", "r_g", "eta", "k_m_N_m_A", *OPTIONAL),
    "limits": ("v_min_m_s", "v_max_m_s"),
}


def vehicle_toml(p: VehicleParams, comments: dict[str, str], header: str) -> str:
    """A vehicle file of `p` that load_vehicle reads back to `p`: `header` (comment lines)
    first, each parameter with its comment from `comments` beside it."""
    lines = [f"# {line}".rstrip() for line in header.splitlines()]
    for section, names in SECTIONS.items():
        lines += ["", f"[{section}]"]
        for name in names:
            value = getattr(p, name)
            if name in OPTIONAL and value == 0.0:
                continue
            note = f"  # {comments[name]}" if name in comments else ""
            lines.append(f"{name} = {value!r}{note}")
    return "\n".join(lines) + "\n"


def load_settings(path: Path | None = None) -> dict:
    """Design settings (sample time, noise ratios, isolation, thresholds)."""
    return _read_toml(path, "calibration.toml")
