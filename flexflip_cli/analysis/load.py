"""Read a run directory's trial journal, a CSV of trials, or a shared run (PostgreSQL), into a
pandas DataFrame. A shared run reads into the same columns as a journal (plus `worker`, `batch`)."""

from __future__ import annotations

import sqlite3
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from flexflip_cli.analysis.journal import _is_shared, connect_readonly, read_manifest  # noqa: F401
from flexflip_cli.errors import InputError
from flexflip_cli.exclusions import active_exclusions, apply_exclusions

REQUIRED_COLUMNS: tuple[str, ...] = ("x_mm", "z_mm", "theta_deg", "success")
COUNTED_OUTCOMES: frozenset[str] = frozenset({"success", "failure"})

_TRUE_TEXT = {"1", "1.0", "true", "t", "yes", "y", "success"}
_FALSE_TEXT = {"0", "0.0", "false", "f", "no", "n", "failure"}


def _read_journal(run_dir: Path) -> pd.DataFrame:
    db_path = run_dir / "trials.sqlite"
    if not db_path.is_file():
        raise InputError(f"{run_dir} is not a run directory (no trials.sqlite)")
    try:
        conn = connect_readonly(db_path)
        try:
            conn.execute("BEGIN")  # the trials and their exclusions from one committed state
            df = pd.read_sql_query("SELECT * FROM trials ORDER BY trial_index", conn)
            return apply_exclusions(df, active_exclusions(conn))
        finally:
            conn.close()
    except (sqlite3.Error, pd.errors.DatabaseError) as exc:
        raise InputError(f"cannot read the trials table of {db_path}: {exc}") from None


def _read_csv(path: Path) -> pd.DataFrame:
    try:
        return pd.read_csv(path)
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as exc:
        first_line = str(exc).strip().splitlines()[0] if str(exc).strip() else "empty file"
        raise InputError(f"cannot read {path} as CSV: {first_line}") from None


def _success_column(raw: pd.Series, path: Path) -> pd.Series:
    """Map 0/1, true/false (any case) and blanks to 1.0 / 0.0 / NaN."""
    if pd.api.types.is_bool_dtype(raw):
        return raw.astype(float)
    if isinstance(raw.dtype, np.dtype) and raw.dtype.kind in "iu":
        # NumPy integers (no missing values): 0/1 is two reductions, not three passes.
        ints = raw.to_numpy()
        if ints.size == 0 or (ints.min() >= 0 and ints.max() <= 1):
            return pd.Series(ints.astype(float), index=raw.index, name=raw.name, copy=False)
    if pd.api.types.is_numeric_dtype(raw):
        array = raw.to_numpy(float, na_value=np.nan)
        bad = ~((array == 0.0) | (array == 1.0) | np.isnan(array))
        if not bad.any():
            return pd.Series(array, index=raw.index, name=raw.name, copy=False)
        values = pd.Series(array, index=raw.index)
        bad = pd.Series(bad, index=raw.index)
    else:
        # The text of each distinct value decides; a column of a million rows holds a few.
        codes, uniques = pd.factorize(raw, use_na_sentinel=True)
        text = pd.Series(uniques, dtype="string").str.strip().str.lower()
        meaning = np.full(len(uniques) + 1, np.nan)  # the last entry: a missing value (code -1)
        meaning[:-1][text.isin(_TRUE_TEXT).fillna(False).to_numpy(bool)] = 1.0
        meaning[:-1][text.isin(_FALSE_TEXT).fillna(False).to_numpy(bool)] = 0.0
        unclear = np.append(np.isnan(meaning[:-1]) & ~(text.isna() | text.isin(["", "nan"])).to_numpy(bool), False)
        values = pd.Series(meaning[codes], index=raw.index)
        bad = pd.Series(unclear[codes], index=raw.index)
    if bool(bad.any()):
        first = raw[bad].iloc[0]
        raise InputError(f"{path}: column 'success' holds {first!r}; expected 0/1 or true/false")
    return values


def load_trials(path: Path | str | object) -> pd.DataFrame:
    """Trials of a run directory (its journal), a CSV or a shared run (`stores.postgres.SharedRun`),
    with `success` as 1.0 / 0.0 / NaN."""
    if _is_shared(path):
        df = path.read_trials()
    else:
        path = Path(path)
        if not path.exists():
            raise InputError(f"{path} does not exist")
        df = _read_journal(path) if path.is_dir() else _read_csv(path)
    missing = [c for c in REQUIRED_COLUMNS if c not in df.columns]
    if missing:
        raise InputError(f"{path} lacks the column(s) {', '.join(missing)}")
    # The frame was just read: it is ours to change, no copy needed.
    df["success"] = _success_column(df["success"], path)
    for column in ("x_mm", "z_mm", "theta_deg"):
        if not pd.api.types.is_float_dtype(df[column]):
            df[column] = pd.to_numeric(df[column], errors="coerce")
    _check_finite_coordinates(df, path)
    if "outcome" not in df.columns:
        # A bare CSV of (x, z, θ, success): every row with a success value is a counted trial.
        # Categorical: three strings and a code per row, not a million strings.
        success = df["success"].to_numpy()
        codes = np.full(success.size, 2, dtype=np.int8)            # excluded, unless
        codes -= (success == 0.0).view(np.int8)                    # failure: 1
        codes -= (success == 1.0).view(np.int8) * np.int8(2)       # success: 0
        df["outcome"] = pd.Categorical.from_codes(codes, categories=["success", "failure", "excluded"])
    return df


def check_fit_options(seed: int | None = None, plot: Path | None = None) -> None:
    """InputError (one line, before anything is read or written) for a seed out of range or
    figures asked onto an existing file; the rule and n_boot are methods.validate_fit_options'."""
    if seed is not None:
        from flexflip_cli.grid import check_seed

        check_seed(seed)
    if plot is None:
        return
    from flexflip_cli.analysis.plotpaths import FIG5_STEM, figure_target

    folder, fig5_stem = figure_target(Path(plot))
    if fig5_stem != FIG5_STEM and not folder.resolve().is_dir():
        raise InputError(f"--plot {plot}: directory {folder} does not exist")
    if fig5_stem == FIG5_STEM and Path(plot).exists() and not Path(plot).is_dir():
        raise InputError(f"--plot {plot} is an existing file; give a directory or a NAME.png for the figures")


def load_pooled(paths: list[Path]) -> pd.DataFrame:
    """The trials of several run directories as one frame, with a `run` column saying whose, when
    they were made on the same grid with the same profile and outcome source (two days, or two
    sessions, of one study); otherwise an InputError naming the first run that differs."""
    import json

    if len(paths) == 1:
        return load_trials(paths[0])
    if len({Path(p).resolve() for p in paths}) != len(paths):
        raise InputError("a run is given twice: its trials would count twice")
    frames, first = [], None
    for path in map(Path, paths):
        if not path.is_dir():
            raise InputError(f"{path}: only run directories are pooled (their manifests give the grid and profile)")
        manifest = read_manifest(path)
        identity = {"grid": manifest.get("grid"), "profile": json.dumps(manifest.get("profile"), sort_keys=True),
                    "outcome source": manifest.get("outcome_source")}
        if first is None:
            first = (path, identity)
        else:
            differs = [what for what in identity if identity[what] != first[1][what]]
            if differs:
                raise InputError(f"{path} has another {differs[0]} than {first[0]}: runs are pooled only when grid, "
                                 "profile and outcome source agree")
        df = load_trials(path)
        df["run"] = str(path)
        frames.append(df)
    return pd.concat(frames, ignore_index=True)


POOLED_ON: tuple[str, ...] = ("grid", "profile", "outcome source")


@dataclass(frozen=True)
class Pooling:
    """Which runs a pooled frame (load_pooled) holds and how many counted trials each gave."""

    runs: tuple[str, ...]
    counted_trials: tuple[int, ...]

    @classmethod
    def of(cls, df: pd.DataFrame) -> "Pooling":
        counted = df.loc[counted_mask(df), "run"].value_counts()
        runs = tuple(dict.fromkeys(df["run"]))
        return cls(runs, tuple(int(counted.get(r, 0)) for r in runs))

    def to_json(self) -> dict[str, object]:
        return {"runs": list(self.runs), "counted_trials": list(self.counted_trials), "agree_on": list(POOLED_ON)}

    def line(self, width: int = 80) -> str:
        """One line: how many runs, that they agree, the counted trials of each (their sum when
        the terms would not fit `width` columns)."""
        head = f"pooled   {len(self.runs)} runs of one grid, profile and outcome source: "
        terms = " + ".join(map(str, self.counted_trials))
        if len(head) + len(terms) + len(" trials") > width:
            terms = str(sum(self.counted_trials))
        return f"{head}{terms} trials"


def _check_finite_coordinates(df: pd.DataFrame, path: Path) -> None:
    """Infinite coordinates are refused (blank ones are missing values and are left out)."""
    if not any(np.isinf(df[c].to_numpy(float, na_value=np.nan)).any()
               for c in ("x_mm", "z_mm", "theta_deg")):
        return
    coords = df[["x_mm", "z_mm", "theta_deg"]].to_numpy(dtype=float)
    bad = np.isinf(coords)
    if bad.any():
        row, col = map(int, np.argwhere(bad)[0])
        where = f"line {row + 2}" if path.is_file() else f"trial row {row + 1}"
        name = ("x_mm", "z_mm", "theta_deg")[col]
        raise InputError(f"{path}: {where}: {name} is {coords[row, col]}, an infinite coordinate (they must be finite)")


def counted_trials(df: pd.DataFrame, *, include_sentinel: bool = False) -> pd.DataFrame:
    """Only success / failure rows with a finite configuration: the trials success rates count.

    Sentinel trials (a `sentinel` column that is 1 or true) watch the rig for drift and are left
    out unless `include_sentinel`; a blank or missing flag means an ordinary trial.
    """
    return df.loc[counted_mask(df, include_sentinel=include_sentinel)]


def counted_mask(df: pd.DataFrame, *, include_sentinel: bool = False) -> np.ndarray:
    """Boolean row mask of `counted_trials` (no copy of the frame)."""
    success = _float_values(df["success"])
    keep = _counted_outcome(df["outcome"]) & ((success == 0.0) | (success == 1.0))
    for column in ("x_mm", "z_mm", "theta_deg"):
        keep &= ~np.isnan(_float_values(df[column]))
    if not include_sentinel and "sentinel" in df.columns:
        keep &= ~_flag(df["sentinel"])
    return keep


def _float_values(column: pd.Series) -> np.ndarray:
    """A column as float64 (NaN for missing), without a copy when it already is one."""
    if column.dtype == np.float64:
        return column.to_numpy()
    return column.to_numpy(float, na_value=np.nan)


def _counted_outcome(outcome: pd.Series) -> np.ndarray:
    """Boolean: the outcome is success or failure. A categorical column (a bare CSV's, see
    load_trials) is decided per category and gathered by code, not compared row by row."""
    if isinstance(outcome.dtype, pd.CategoricalDtype):
        counted = np.flatnonzero(outcome.cat.categories.isin(COUNTED_OUTCOMES))
        codes = outcome.cat.codes.to_numpy()
        if counted.size <= 4:  # a comparison of the small codes per counted category
            keep = np.zeros(codes.shape, dtype=bool)
            for code in counted:
                keep |= codes == code
            return keep
        return np.append(np.isin(np.arange(len(outcome.cat.categories)), counted), False)[codes]
    return outcome.isin(COUNTED_OUTCOMES).to_numpy(bool)


def _flag(raw: pd.Series) -> np.ndarray:
    """True where a flag column holds 1 / true / yes (any case); blanks and anything else: False."""
    if pd.api.types.is_bool_dtype(raw):
        return raw.to_numpy(bool)
    numeric = pd.to_numeric(raw, errors="coerce").eq(1.0).to_numpy(bool)
    text = raw.astype("string").str.strip().str.lower().isin({"true", "t", "yes", "y"}).fillna(False)
    return numeric | text.to_numpy(bool)
