"""The sweep grid: inclusive ranges of x, z, θ, repeats, and the order trials run in."""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from flexflip_cli.errors import GridError

ORDERS = ("random", "serpentine", "blocked")
# The largest run: 200 000 trials, 22 × the paper's 9100 (about three weeks of rig time at
# 9 s a trial); the plan of such a run takes some 100 MB to build. Above it, refused.
MAX_TRIALS = 200_000


@dataclass(frozen=True)
class AxisRange:
    """An inclusive range START:STOP:STEP (STOP is included when it lies on the step)."""

    start: float
    stop: float
    step: float

    @classmethod
    def parse(cls, text: str, name: str) -> AxisRange:
        """Parse 'START:STOP:STEP' or a single value 'V'."""
        parts = text.strip().split(":")
        try:
            values = [float(p) for p in parts]
        except ValueError:
            raise GridError(f"--{name}: expected START:STOP:STEP, got {text!r}") from None
        if len(values) == 1:
            values = [values[0], values[0], 1.0]
        if len(values) != 3:
            raise GridError(f"--{name}: expected START:STOP:STEP, got {text!r}")
        return cls.checked(*values, name=name).reaching_stop(f"--{name} {text.strip()}")

    def reaching_stop(self, where: str) -> AxisRange:
        """This range, if STOP is one of its values; a range whose step passes STOP by is refused,
        since an inclusive range that silently ends short is not what was asked for."""
        last = float(self.values()[-1])
        if not math.isclose(last, self.stop, rel_tol=0.0, abs_tol=1e-6 * max(1.0, abs(self.step))):
            values = [f"{v:g}" for v in self.values()]
            shown = ", ".join(values if len(values) <= 4 else [*values[:3], "…", values[-1]])
            raise GridError(f"{where}: STOP {self.stop:g} is not reached by steps of {self.step:g} from {self.start:g} "
                            f"(the values would be {shown}); give STOP {last:g} or {last + self.step:g}")
        return self

    @classmethod
    def checked(cls, start: float, stop: float, step: float, name: str) -> AxisRange:
        if not all(math.isfinite(v) for v in (start, stop, step)):
            raise GridError(f"{name}: values must be finite numbers")
        if step <= 0:
            raise GridError(f"{name}: step must be > 0, got {step:g}")
        if stop < start:
            raise GridError(f"{name}: range is reversed ({start:g} > {stop:g})")
        n = (stop - start) / step + 1
        if not n <= MAX_TRIALS:  # also an overflow to inf
            raise GridError(f"{name}: {start:g}:{stop:g}:{step:g} has {n:.3g} values, above the bound of {MAX_TRIALS:,} trials per run")
        return cls(float(start), float(stop), float(step))

    @property
    def count(self) -> int:
        """How many values the range holds (computed, not enumerated)."""
        return int(math.floor((self.stop - self.start) / self.step + 1e-9)) + 1

    def values(self) -> np.ndarray:
        n = self.count
        # Rounding keeps 0.1-steps from drifting to 0.30000000000000004.
        return np.round(self.start + self.step * np.arange(n), 9)

    def as_list(self) -> list[float]:
        return [self.start, self.stop, self.step]


@dataclass(frozen=True)
class GridSpec:
    """The configurations x × z × θ, each run `repeats` times."""

    x: AxisRange
    z: AxisRange
    theta: AxisRange
    repeats: int = 5

    def __post_init__(self) -> None:
        if self.repeats < 1:
            raise GridError(f"repeats must be >= 1, got {self.repeats}")
        n = self.n_trials
        if n > MAX_TRIALS:
            raise GridError(
                f"the grid has {n:,} trials (x {self.x.count:,} × z {self.z.count:,} × θ {self.theta.count:,} "
                f"× {self.repeats:,} repeats), above the bound of {MAX_TRIALS:,} trials per run")

    @classmethod
    def paper(cls) -> GridSpec:
        """The paper's Table I: x 30–90/10 mm, z 116–135/1 mm, θ 0–12/1°, 5 repeats."""
        return cls(AxisRange(30, 90, 10), AxisRange(116, 135, 1), AxisRange(0, 12, 1), 5)

    @classmethod
    def from_toml(cls, path: Path) -> GridSpec:
        """A grid file: `x = [start, stop, step]` (or "start:stop:step"), z, theta, repeats."""
        try:
            data = tomllib.loads(Path(path).read_text())
        except FileNotFoundError:
            raise GridError(f"grid file not found: {path}") from None
        except (OSError, UnicodeDecodeError) as exc:
            raise GridError(f"cannot read grid file {path}: {exc}") from None
        except tomllib.TOMLDecodeError as exc:
            raise GridError(f"grid file {path}: malformed TOML: {exc}") from None
        spec = cls.from_mapping(data, where=str(path))
        for name in ("x", "z", "theta"):
            if name in data:
                getattr(spec, name).reaching_stop(f"{path}: {name}")
        return spec

    @classmethod
    def from_mapping(cls, data: dict, where: str = "grid") -> GridSpec:
        unknown = set(data) - {"x", "z", "theta", "repeats"}
        if unknown:
            raise GridError(f"{where}: unknown key {sorted(unknown)[0]!r}")
        default = cls.paper()
        axes = {}
        for name in ("x", "z", "theta"):
            value = data.get(name)
            if value is None:
                axes[name] = getattr(default, name)
            elif isinstance(value, str):
                axes[name] = AxisRange.parse(value, name)
            elif (
                isinstance(value, list)
                and len(value) == 3
                and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)
            ):
                axes[name] = AxisRange.checked(*value, name=f"{where}: {name}")
            else:
                raise GridError(f"{where}: {name} must be [start, stop, step]")
        repeats = data.get("repeats", default.repeats)
        if not isinstance(repeats, int) or isinstance(repeats, bool):
            raise GridError(f"{where}: repeats must be an integer")
        return cls(axes["x"], axes["z"], axes["theta"], repeats)

    def to_mapping(self) -> dict:
        return {
            "x": self.x.as_list(),
            "z": self.z.as_list(),
            "theta": self.theta.as_list(),
            "repeats": self.repeats,
        }

    def configs(self) -> np.ndarray:
        """All (x, z, θ) in lexicographic order; row i is configuration index i."""
        xs, zs, ts = self.x.values(), self.z.values(), self.theta.values()
        mesh = np.stack(np.meshgrid(xs, zs, ts, indexing="ij"), axis=-1)
        return mesh.reshape(-1, 3)

    @property
    def n_configs(self) -> int:
        return self.x.count * self.z.count * self.theta.count

    @property
    def n_trials(self) -> int:
        return self.n_configs * self.repeats


@dataclass(frozen=True)
class PlannedTrial:
    """One trial of the plan; `trial_index` is its position in the run order.

    `batch` is the adaptive design's batch number (None in a grid sweep).
    A sentinel trial (sentinel.py) has `sentinel` set, `config_index` −1 and its ordinal as `repeat`.
    """

    trial_index: int
    config_index: int
    repeat: int
    x_mm: float
    z_mm: float
    theta_deg: float
    batch: int | None = None
    sentinel: bool = False


MAX_SEED = 2**63 - 1  # a seed is stored as an SQLite integer


def check_seed(seed: int, name: str = "--seed") -> None:
    """GridError unless `seed` is an integer in 0..2**63 - 1 (what numpy and the journal take)."""
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed <= MAX_SEED:
        raise GridError(f"{name} must be an integer from 0 to {MAX_SEED}, got {seed!r}")


def plan_order(grid: GridSpec, order: str = "random", seed: int = 0) -> list[PlannedTrial]:
    """The trials in the order they will run.

    random: every trial shuffled (seeded), so drift over days cannot masquerade as an effect.
    blocked: configurations shuffled (seeded), each configuration's repeats back to back.
    serpentine: boustrophedon over x, z, θ so consecutive configurations are grid neighbours
    (least arm travel), repeats back to back.
    """
    if order not in ORDERS:
        raise GridError(f"--order must be one of {', '.join(ORDERS)}, got {order!r}")
    check_seed(seed)
    configs = grid.configs()
    nx, nz, nt = len(grid.x.values()), len(grid.z.values()), len(grid.theta.values())
    reps = grid.repeats
    if order == "random":
        rng = np.random.default_rng(seed)
        flat = rng.permutation(len(configs) * reps)
        pairs = [(int(i // reps), int(i % reps)) for i in flat]
    elif order == "blocked":
        rng = np.random.default_rng(seed)
        pairs = [(int(c), r) for c in rng.permutation(len(configs)) for r in range(reps)]
    else:
        pairs = []
        step = 0
        for ix in range(nx):
            zs = range(nz) if ix % 2 == 0 else range(nz - 1, -1, -1)
            for iz in zs:
                ts = range(nt) if step % 2 == 0 else range(nt - 1, -1, -1)
                step += 1
                for it in ts:
                    c = (ix * nz + iz) * nt + it
                    pairs.extend((c, r) for r in range(reps))
    return [
        PlannedTrial(i, c, r, float(configs[c, 0]), float(configs[c, 1]), float(configs[c, 2]))
        for i, (c, r) in enumerate(pairs)
    ]
