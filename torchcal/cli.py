"""Command line: ``python -m torchcal ...`` and the ``torchcal`` console script share :func:`main`."""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import sys
import warnings as warnings_module
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

__all__ = ["main"]


_TWO_PI = 2.0 * math.pi
_RADIAN_MAX_DEG = 10.0  # real degree poses almost always move some joint farther than this
_LIST_OPTIONS_MM = ("--marker-mm", "--box-mm", "--eval-box-mm")  # comma lists that may start with '-'


def _warn(message: str, warnings: list | None = None) -> None:
    """Collect ``message`` in ``warnings`` (printed later) or print it now on stderr."""
    if warnings is None:
        print(f"warning: {message}", file=sys.stderr)
    else:
        warnings.append(message)


def _check_nonempty(path, what: str = "") -> None:
    """ValueError naming ``path`` if it holds nothing but white space (FileNotFoundError if missing)."""
    from pathlib import Path

    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    with open(p, "rb") as f:
        head = f.read(4096)
        empty = not head.strip() and not f.read(1)
    if empty:
        raise ValueError(f"{path}: the file is empty{'; expected ' + what if what else ''}")


def _pose_columns(n_joints: int) -> list[str]:
    return [f"q{j + 1}_deg" for j in range(n_joints)]


def _numeric_rows(df, cols, path, first_row: int = 1) -> torch.Tensor:
    """``df[cols]`` as float64; ValueError naming file, row, line and column of the first bad cell
    (the readers' message; ``first_row`` is the file row of ``df``'s first row, for chunks)."""
    import torch

    from .readers.csv import numeric_columns

    try:
        return numeric_columns(df.reset_index(drop=True), cols, path)
    except ValueError as exc:
        if first_row == 1:
            raise
        import re

        m = re.match(r"^(.*?), row (\d+) \(line (\d+)\)(.*)$", str(exc), re.S)
        if not m:
            raise
        r = int(m.group(2)) + first_row - 1
        raise ValueError(f"{m.group(1)}, row {r} (line {r + 1}){m.group(4)}") from None


class _PoseChecks:
    """Unit and joint-limit checks of a poses file, accumulated over its chunks."""

    def __init__(self, path, cols, chain=None):
        self.path, self.cols, self.chain = path, cols, chain
        self.max_abs = 0.0
        self.n_outside = 0
        self.first_outside = None

    def update(self, q_deg: torch.Tensor, first_row: int = 1) -> None:
        if q_deg.numel():
            self.max_abs = max(self.max_abs, float(q_deg.abs().max()))
        limits = None if self.chain is None else self.chain.joint_limits
        if limits is None:
            return
        import torch

        bad = self.chain.outside_limits(torch.deg2rad(q_deg))  # only limits the robot file states
        n = int(bad.sum())
        if n and self.first_outside is None:
            lim = torch.rad2deg(self.chain.limits_tensor())
            i, j = (int(v) for v in bad.nonzero()[0])
            self.first_outside = (first_row + i, j, float(q_deg[i, j]), float(lim[j, 0]), float(lim[j, 1]))
        self.n_outside += n

    def report(self, warnings: list | None = None) -> None:
        if 0.0 < self.max_abs <= _TWO_PI and self.max_abs < _RADIAN_MAX_DEG:
            _warn(f"{self.path}: columns {self.cols}: values look like radians; the column names say degrees "
                  f"(largest |value| {self.max_abs:.4g}, below {_RADIAN_MAX_DEG:g} deg); convert with "
                  "degrees = radians x 180 / pi", warnings)
        if self.first_outside is not None:
            r, j, v, lo, hi = self.first_outside
            more = f" ({self.n_outside - 1} more value(s) outside the limits)" if self.n_outside > 1 else ""
            _warn(f"{self.path}, row {r} (line {r + 1}): {self.cols[j]} = {v:g} deg is outside the joint limits "
                  f"[{round(lo, 3):g}, {round(hi, 3):g}] deg{more}; computing anyway", warnings)


def _read_poses(path: str, n_joints: int, chain=None, warnings: list | None = None) -> torch.Tensor:
    """Joint angles in rad, shape (N, n_joints), from a CSV with columns q1_deg..qn_deg.

    Bad cells are refused naming file, row and column; radians in the degree columns and (given
    ``chain``) joints past their limits are warned about (``warnings``: collect instead of print)."""
    import torch

    from .readers.csv import load_table, require_columns

    cols = _pose_columns(n_joints)
    _check_nonempty(path, f"a header {','.join(cols)} and one row per pose")
    df = load_table(path)
    require_columns(df, cols, path)
    q = _numeric_rows(df, cols, path)
    checks = _PoseChecks(path, cols, chain)
    checks.update(q)
    checks.report(warnings)
    return torch.deg2rad(q)


def _joint_table(path: str, chain, warnings: list) -> torch.Tensor:
    """Joint readings of ``chain`` from a CSV, SI ``(N, n_joints)``: per joint ``q<j>_deg`` or
    ``<joint name>_deg`` (revolute), ``q<j>_mm`` or ``<joint name>_mm`` (prismatic), as the data readers
    take them. Radians in degree columns and readings past the stated limits are warned about."""
    import types

    import torch

    from .calibrate import reading_warnings
    from .readers.csv import load_table, numeric_columns, require_columns

    names = chain.meta.get("joints") or [None] * chain.n_joints
    prismatic = [not r for r in chain.joint_is_rotation]
    _check_nonempty(path, "a header with one column per joint and one row per pose")
    df = load_table(path)
    cols = []
    for j, (n, pri) in enumerate(zip(names, prismatic)):
        unit = "mm" if pri else "deg"
        options = [f"q{j + 1}_{unit}"] + ([f"{n}_{unit}"] if n else [])
        hit = [c for c in options if c in df.columns]
        if not hit:
            require_columns(df, [" or ".join(options)], path)
        cols.append(hit[0] if hit else options[0])
    q = numeric_columns(df, cols, path)
    deg = [j for j, pri in enumerate(prismatic) if not pri]
    checks = _PoseChecks(path, [cols[j] for j in deg])
    checks.update(q[:, deg])
    checks.report(warnings)
    scale = torch.tensor([1e-3 if pri else math.pi / 180 for pri in prismatic], dtype=q.dtype, device=q.device)
    q = q * scale
    warnings += reading_warnings(chain, q, types.SimpleNamespace(source=path, rows=tuple(range(1, len(q) + 1))))
    return q


def _iter_poses(path: str, chain, chunk_rows: int, warnings: list | None = None):
    """``(first row, q rad (n, n_joints))`` chunk by chunk (at most ``chunk_rows`` rows in memory)."""
    import torch

    import pandas as pd

    from .readers.csv import require_columns

    cols = _pose_columns(chain.n_joints)
    _check_nonempty(path, f"a header {','.join(cols)} and one row per pose")
    checks = _PoseChecks(path, cols, chain)
    first = 1
    try:
        reader = pd.read_csv(path, dtype=str, keep_default_na=False, chunksize=chunk_rows)
        for df in reader:
            df.columns = [str(c).strip() for c in df.columns]
            require_columns(df, cols, path)
            q = _numeric_rows(df, cols, path, first)
            checks.update(q, first)
            yield first, torch.deg2rad(q)
            first += len(df)
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: cannot read the table: {e}") from e
    if first == 1:
        raise ValueError(f"{path}: the file holds a header but no data rows")
    checks.report(warnings)


def _json_kind(v) -> str:
    if v is None:
        return "null"
    if isinstance(v, bool):
        return "true" if v else "false"
    kind = {dict: "an object", list: "a list", str: "a string"}.get(type(v), type(v).__name__)
    return f"{kind} {v!r}"


def _read_errors(path: str | None, chain) -> torch.Tensor | None:
    """ERRORS.json ``{name: value in m or rad}`` as an error vector; every bad entry is named."""
    import torch

    if path is None:
        return None
    _check_nonempty(path, "a JSON object {name: value in m or rad}")
    with open(path) as f:
        text = f.read()
    try:
        values = json.loads(text)
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}, line {e.lineno}, column {e.colno}: not valid JSON: {e.msg}") from None
    if not isinstance(values, dict):
        raise ValueError(f"{path}: expected a JSON object {{name: value in m or rad}}, got {_json_kind(values)}")
    for k, v in values.items():
        if isinstance(v, bool):
            raise ValueError(f"{path}: {k} = {_json_kind(v)}: expected a number (m or rad)")
        if not isinstance(v, (int, float)):
            raise ValueError(f"{path}: parameter {k!r}: expected a number (m or rad), got {_json_kind(v)}")
        if not math.isfinite(v):
            raise ValueError(f"{path}: parameter {k!r}: {v} is not a finite number (m or rad)")
    from .errors import check_names

    check_names(f"{path}", list(values), chain.error_names)
    rotation = dict(zip(chain.error_names, chain.param_is_rotation))
    for k, v in values.items():
        if rotation[k] and abs(v) >= 0.5:
            raise ValueError(f"{path}: {k} = {v} rad: errors are small deviations in m and rad; did you give "
                             f"degrees? ({v} deg = {math.radians(v):.6g} rad)")
        if not rotation[k] and abs(v) >= 1.0:
            raise ValueError(f"{path}: {k} = {v} m: errors are small deviations in m and rad; did you give mm? "
                             f"({v} mm = {v * 1e-3:g} m)")
    return chain.errors_from_dict(values)


def _parse_mm_list(option: str, value, n: int, what: str) -> list[float]:
    """``value`` ``"a,b,c"`` as ``n`` finite floats (mm); ValueError naming ``option`` otherwise."""
    try:
        v = [float(x) for x in str(value).split(",")]
    except ValueError:
        v = None
    if v is None or len(v) != n or not all(math.isfinite(x) for x in v):
        raise ValueError(f"{option} needs {what} in mm, got {value!r}")
    return v


def _marker(args):
    if getattr(args, "marker_mm", None) is None:
        return None
    return [x * 1e-3 for x in _parse_mm_list("--marker-mm", args.marker_mm, 3, "X,Y,Z")]


def _parse_points(value, allow_list: bool) -> tuple[int, ...]:
    """``--points``: a count >= 1 (a comma list of counts for other robots)."""
    items = str(value).split(",")
    try:
        pts = tuple(int(v) for v in items)
    except ValueError:
        pts = ()
    if not pts or any(p < 1 for p in pts) or (len(pts) > 1 and not allow_list):
        form = "a number of points >= 1" + (" or a comma list of them (32,64)" if allow_list else "")
        raise ValueError(f"--points needs {form}, got {value!r}")
    return pts


def _join_negative_values(argv: list[str]) -> list[str]:
    """``--marker-mm -50,0,-60`` -> ``--marker-mm=-50,0,-60`` (argparse takes a value starting with
    '-' that is not a plain number for an option)."""
    out, i = [], 0
    while i < len(argv):
        a = argv[i]
        if a in _LIST_OPTIONS_MM and i + 1 < len(argv) and argv[i + 1].startswith("-") and argv[i + 1] != "--" \
                and not argv[i + 1].startswith("--"):
            out.append(f"{a}={argv[i + 1]}")
            i += 2
            continue
        out.append(a)
        i += 1
    return out


def _is_puma(args) -> bool:
    return getattr(args, "robot", "puma560") == "puma560"


def _robot(args):
    from .builders import load_robot
    from .robots import puma560

    if _is_puma(args):
        return puma560(eq25=args.eq25, tool=_marker(args))
    return load_robot(args.robot, tip=args.tip, tool=_marker(args))


def _write_xyz_mm(out, p_mm: torch.Tensor) -> None:
    """Rows ``x,y,z`` with 6 decimals (``f"{v:.6f}"``)."""
    import torch

    import numpy as np

    np.savetxt(out, p_mm.detach().cpu().numpy(), fmt="%.6f", delimiter=",")


def _cmd_fk(args) -> int:
    import os

    from .kinematics import tcp_position

    if args.chunk_rows < 1:
        raise ValueError(f"--chunk-rows needs a number of rows >= 1, got {args.chunk_rows}")
    check_output_path("--out", args.out)
    chain = _robot(args)
    errors = _read_errors(args.errors, chain)
    # stream: at most --chunk-rows poses in memory; to a temporary file renamed at the end (no partial
    # --out file on a bad row), or to stdout
    tmp = None if args.out is None else f"{args.out}.tmp-{os.getpid()}"
    out = sys.stdout if tmp is None else open(tmp, "w")
    try:
        for first, q in _iter_poses(args.poses, chain, args.chunk_rows):
            p = tcp_position(chain, q, errors) * 1000.0
            if first == 1:
                out.write("x_mm,y_mm,z_mm\n")
            _write_xyz_mm(out, p)
        if tmp is not None:
            out.close()
            os.replace(tmp, args.out)
            tmp = None
    finally:
        if tmp is not None:
            out.close()
            os.unlink(tmp)
    return 0


def _cmd_identifiability(args) -> int:
    from .identifiability import check_threshold, identifiability
    from .robots import puma560, puma560_params

    check_threshold(args.threshold)  # before reading or computing anything
    reduction = None
    if _is_puma(args):
        chain = puma560(eq25=args.eq25, tool="flange" if args.data == "flange" else _marker(args))
        params = puma560_params(args.data)
    else:
        from .builders import load_robot
        from .identifiability import identifiable_parameters

        if args.data == "flange":
            raise ValueError("--data flange is for the paper's PUMA; for other robots give --marker-mm 0,0,0")
        chain = load_robot(args.robot, tip=args.tip, tool=_marker(args))
        if args.data == "pose":
            from .builders import urdf_chain

            if chain.meta.get("kind") != "urdf":
                raise ValueError("--data pose for non-PUMA robots is supported for URDF robots")
            chain = urdf_chain(args.robot.partition(":")[2], args.tip, tool=_marker(args) or (0, 0, 0),
                               tool_orientation=True)
        reduction = identifiable_parameters(chain, args.data)
        params = reduction.kept
    q = _read_poses(args.poses, chain.n_joints, chain)
    rep = identifiability(chain, q, params, errors=_read_errors(args.errors, chain),
                          scaling=args.scaling, data="pose" if args.data == "pose" else "position",
                          threshold=args.threshold)
    if args.json:
        out = rep.to_dict()
        if reduction is not None:
            out["reduction"] = reduction.to_dict()
        print(json.dumps(out, indent=1))
        return 0
    if reduction is not None:
        print(f"complete model: {chain.n_params} parameters; identifiable from {args.data} data: "
              f"{len(reduction.kept)} (removed {len(reduction.removed)})")
    print(f"{rep.n_params} parameters, {rep.n_equations} equations from {rep.n_poses} poses")
    print(f"rank {rep.rank} (tolerance {rep.rtol:.1e} x S1)")
    cond = f"{rep.cond_scaled:.4g}" if rep.rank == rep.n_params else \
        f"inf (rank {rep.rank} < {rep.n_params}; {rep.cond_scaled_rank:.4g} over the rank)"
    print(f"condition number: unscaled {rep.cond_unscaled:.4g}, scaled ({rep.scaling}) {cond}")
    print("weakest direction (|v_r|): " + ", ".join(f"{n} {w:.3f}" for n, w in rep.weakest[:6]))
    if rep.dependencies:
        print("exact dependencies: " + "; ".join(" ~ ".join(g) for g in rep.dependencies))
    steps = " -> ".join(f"-{s.removed} ({s.cond_scaled_after:.4g})" for s in rep.pruning) or "none needed"
    print(f"pruning to cond < {rep.threshold:g}: {steps}; {len(rep.kept)} parameters kept")
    print("observability: " + ", ".join(f"{k} {v:.3e}" for k, v in rep.indices.items() if k != "L"))
    return 0


def _campaign_box(option: str, value):
    """``--box-mm`` / ``--eval-box-mm`` ``xmin,xmax,ymin,ymax,zmin,zmax`` (mm) as a Box, refused naming the option."""
    from .plan import Box

    if not value:
        return None
    v = _parse_mm_list(option, value, 6, "xmin,xmax,ymin,ymax,zmin,zmax")
    for k, a in enumerate("xyz"):
        if not v[2 * k] < v[2 * k + 1]:
            raise ValueError(f"{option} {value}: {a}min must be < {a}max, got {v[2 * k]:g} >= {v[2 * k + 1]:g}")
    return Box.from_mm(v, option.lstrip("-"))


def _cmd_campaign(args) -> int:
    from . import campaign
    from .scenario import CampaignConfig, load_scenario, parse_model

    points = _parse_points(args.points, allow_list=not _is_puma(args))
    for option, v in (("--trials", args.trials), ("--repeats", args.repeats)):
        if v < 1:
            raise ValueError(f"{option} needs a number >= 1, got {v}")
    if args.R_mm is not None and not (math.isfinite(args.R_mm) and args.R_mm >= 0):
        raise ValueError(f"--R-mm needs a repeatability >= 0 in mm, got {args.R_mm:g}")
    check_output_path("--out", args.out)
    robot = not _is_puma(args)
    # options the other kind of campaign would silently ignore
    given = {"--scenario": args.scenario is not None, "--meas": args.meas != "S2", "--volume": args.volume != "V1",
             "--eval": args.eval is not None, "--models": args.models is not None, "--repeats": args.repeats != 1,
             "--eq25": args.eq25 != "z"} if robot else \
        {"--box-mm": bool(args.box_mm), "--eval-box-mm": bool(args.eval_box_mm),
         "--marker-mm": args.marker_mm is not None, "--tip": args.tip is not None}
    unused = [k for k, v in given.items() if v]
    if unused:
        raise ValueError(f"{', '.join(unused)}: not used by a campaign on " +
                         (f"--robot {args.robot} (it measures at random configurations or on --box-mm, evaluates on "
                          "random ones or on --eval-box-mm, with the identifiable parameter set); for a scenario "
                          "campaign leave --robot out" if robot else
                          "a scenario (its robot, tool and regions come from the scenario file: --meas, --volume, "
                          "--eval); for another robot give --robot dh:FILE or urdf:FILE"))
    outputs = []
    if robot:
        _check_robot_file(args)
        chain = _robot(args)
        boxes = {k: _campaign_box(o, getattr(args, k)) for k, o in (("box_mm", "--box-mm"),
                                                                    ("eval_box_mm", "--eval-box-mm"))}
        res = campaign.run_robot_campaign(chain, n_points=points, trials=args.trials, seed=args.seed,
                                          repeatability=(0.05 if args.R_mm is None else args.R_mm) * 1e-3,
                                          meas_box=boxes["box_mm"], eval_box=boxes["eval_box_mm"])
        if args.out:
            outputs.append(("--out", args.out, res.frame.to_csv(index=False)))
        failed = _write_outputs(outputs)
        summary = res.summary()
        if args.json:
            print(json.dumps({"summary": summary.to_dict(orient="records"), "n_params": len(res.params),
                              "params": list(res.params), "wall_time_s": res.wall_time_s}, indent=1))
        else:
            print(f"{len(res.params)} identifiable parameters; held-out accuracy (mm):")
            print(summary.to_string(index=False, float_format=lambda v: f"{v:.4f}"))
    else:
        try:
            scenario = load_scenario(args.scenario, eq25=args.eq25)
        except FileNotFoundError as exc:
            why = str(exc) if "shipped" in str(exc) else "no such file"
            raise ValueError(f"--scenario {args.scenario}: {why}; expected a scenario JSON file or the name of a "
                             "shipped scenario") from None
        measure = sorted(scenario.measurement_regions) + ["random"]
        if args.meas not in measure:
            raise ValueError(f"--meas {args.meas!r}: unknown measurement region; the scenario has {measure}")
        if args.volume and args.meas != "random" and args.volume not in scenario.measurement_volumes:
            raise ValueError(f"--volume {args.volume!r}: unknown measurement volume; the scenario has "
                             f"{sorted(scenario.measurement_volumes)} (or '' for the region as it is)")
        evals = tuple(r.strip() for item in (args.eval or ["E1,E2,E3"]) for r in item.split(",") if r.strip())
        if not evals:
            raise ValueError(f"--eval needs at least one region name, got {','.join(args.eval)!r}")
        valid = sorted(scenario.evaluation_regions) + sorted(scenario.evaluation_volumes) + ["random"]
        for r in evals:
            if r not in valid:
                raise ValueError(f"--eval {r!r}: unknown evaluation region; the scenario has {valid}")
        models = tuple(m.strip() for m in args.models.split(",") if m.strip()) if args.models else \
            scenario.default_models()
        if not models:
            raise ValueError(f"--models needs at least one model spec (27, pruned, identifiable, ...), got "
                             f"{args.models!r}")
        for m in models:
            try:
                names = parse_model(m)
            except ValueError as exc:
                raise ValueError(f"--models: {exc}") from None
            if names is not None and 3 * points[0] < len(names):
                raise ValueError(f"--points {points[0]}: model {m!r} has {len(names)} parameters and {points[0]} "
                                 f"points give {3 * points[0]} equations; use --points {-(-len(names) // 3)} or more")
        cfg = CampaignConfig(meas_region=args.meas, meas_volume=args.volume or None, eval_regions=evals,
                             n_points=points[0], repeats=args.repeats,
                             repeatability=None if args.R_mm is None else args.R_mm * 1e-3,
                             models=models, trials=args.trials, seed=args.seed)
        try:
            cfg.validate(scenario)
        except ValueError as exc:
            raise ValueError(f"{exc} (--models / --meas / --eval on scenario {scenario.name!r})") from None
        res = campaign.run_campaign(scenario, cfg)
        if args.out:
            outputs.append(("--out", args.out, res.frame.to_csv(index=False)))
        failed = _write_outputs(outputs)
        summary = res.summary()
        if args.json:
            print(json.dumps({"summary": summary.to_dict(orient="records"), "wall_time_s": res.wall_time_s,
                              "model_params": {k: list(v) for k, v in res.model_params.items()}}, indent=1))
        else:
            print(summary.to_string(index=False, float_format=lambda v: f"{v:.4f}"))
            print(f"{cfg.trials} trials x {len(cfg.models)} models in {res.wall_time_s:.2f} s")
    if failed:
        for f in failed:
            print(f"torchcal campaign: error: could not write {f}", file=sys.stderr)
        return 2
    return 0


def _cmd_reproduce(args) -> int:
    import time

    from pathlib import Path

    from .reproduce import Mode, load_experiments, run_experiments

    if Path(args.out).exists() and not Path(args.out).is_dir():
        raise ValueError(f"--out {args.out}: is a file; give a folder for the results")
    exps = load_experiments(args.experiments, [o for item in (args.only or []) for o in item.split(",") if o])
    t0 = time.perf_counter()
    res = run_experiments(exps, args.out, mode=Mode(quick=not args.full, trials=args.trials), n_jobs=args.n_jobs,
                          backend=args.backend, scheduler=args.scheduler, force=args.force)
    for name, r in res.items():
        for c in r["claims"]:
            verdict = "agrees " if c.agrees else ("differs" if c.agrees is not None else "n/a    ")
            print(f"[{verdict}] {c.claim}: paper {c.paper}; torchcal {c.torchcal}")
    print(f"wrote {args.out}/REPORT.md ({len(res)} experiments) in {time.perf_counter() - t0:.1f} s")
    return 0


def check_output_path(option: str, path: str | None) -> None:
    """Refuse, before any computation, an output path that cannot be written (exit 2 naming the
    option): the path must not be a folder, its folder must exist and take a new file -- tried by
    creating a separate probe file there and removing it (``os.access`` says yes as root on a
    read-only mount) -- and a file already there must open for appending (neither truncated nor
    changed: outputs replace it only once they are complete)."""
    import os
    import tempfile
    from pathlib import Path

    if path is None:
        return
    p = Path(path)
    if p.is_dir():
        raise ValueError(f"{option} {path}: is a folder; give a file name")
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.is_dir():
        raise ValueError(f"{option} {path}: the folder {parent} does not exist; create it first")
    if not os.access(parent, os.W_OK):
        raise ValueError(f"{option} {path}: the folder {parent} is not writable")
    try:
        fd, probe = tempfile.mkstemp(prefix=f".{p.name}.", suffix=".torchcal-probe", dir=parent)
    except OSError as exc:
        raise ValueError(f"{option} {path}: cannot create a file in the folder {parent} "
                         f"({exc.strerror or exc}); choose a folder you can write to") from None
    os.close(fd)
    try:
        os.unlink(probe)
    except OSError:
        pass
    if p.exists():
        try:
            with open(p, "ab"):
                pass
        except OSError as exc:
            raise ValueError(f"{option} {path}: the file exists and cannot be written ({exc.strerror or exc})") from None


def _write_outputs(outputs) -> list[str]:
    """Write every ``(option, path, text or bytes)`` through a temporary file renamed over the path
    (no partial output); one failure does not stop the others. A result that cannot be written is
    saved to a new file in the system's temporary folder, named in the message, so a finished result
    is never lost. Returns the failures as messages (``"OPTION PATH: reason; saved to FILE instead"``)."""
    import os
    import tempfile
    from pathlib import Path

    failed = []
    for option, path, text in outputs:
        data = text if isinstance(text, bytes) else text.encode()
        tmp = f"{path}.tmp-{os.getpid()}"
        try:
            with open(tmp, "wb") as f:
                f.write(data)
            os.replace(tmp, path)
        except OSError as exc:
            try:
                os.unlink(tmp)
            except OSError:
                pass
            msg = f"{option} {path}: {exc.strerror or exc}"
            try:
                fd, saved = tempfile.mkstemp(prefix=f"torchcal-{Path(path).stem}-", suffix=Path(path).suffix)
                with os.fdopen(fd, "wb") as f:
                    f.write(data)
                msg += f"; the result was saved to {saved} instead"
            except OSError as exc2:
                msg += f"; saving it in the temporary folder failed too ({exc2.strerror or exc2})"
            failed.append(msg)
    return failed


def _data_spec(spec: str, option: str | None = None) -> str:
    """``FORMAT:PATH``; a bare path is torchcal's CSV. A ``WORD:PATH`` whose WORD is no format (and
    which is no file either) is refused naming ``option`` and the formats."""
    import re
    from pathlib import Path

    from .readers import FORMATS

    fmt, sep, _ = spec.partition(":")
    if sep and fmt in FORMATS:
        return spec
    if sep and re.fullmatch(r"[A-Za-z]\w+", fmt) and not Path(spec).exists():
        where = f"{option} {spec}" if option else spec
        raise ValueError(f"{where}: unknown format {fmt!r}; expected one of {', '.join(FORMATS)} (FORMAT:PATH), "
                         "or a bare path for torchcal's CSV")
    return f"csv:{spec}"


FOLDER_FORMATS = ("mukca",)  # formats whose data set is a folder, not a file


def _read_data(option: str, spec: str, warnings: list | None = None):
    """Measurements of ``spec`` (``FORMAT:PATH``), refused right after reading when they hold NaN/Inf
    (naming the file and rows) and when the file is missing or empty. What the reader warns about
    (:class:`~torchcal.measurements.DataWarning`: partial noise figures, repeated samples) goes to
    ``warnings`` (printed now on stderr when None)."""
    import torch

    from . import readers
    from .measurements import DataWarning

    spec = _data_spec(spec, option)
    fmt, _, path = spec.partition(":")
    if fmt in FOLDER_FORMATS:
        if not Path(path).is_dir():
            raise FileNotFoundError(f"{option} {path}: no such folder (a {fmt} data set is a folder)")
    else:
        try:
            _check_nonempty(path, "a header and one row per sample")
        except FileNotFoundError:
            raise FileNotFoundError(f"{option} {path}: no such file") from None
    with warnings_module.catch_warnings(record=True) as caught:
        warnings_module.simplefilter("always", DataWarning)
        data = readers.read_measurements(spec)
    for w in caught:
        if issubclass(w.category, DataWarning):
            _warn(str(w.message), warnings)
        else:
            warnings_module.warn_explicit(w.message, w.category, w.filename, w.lineno)
    fields = {"joint readings": data.q, "points": data.points, "poses": data.poses, "point_std": data.point_std,
              "rotation_std": data.rotation_std, "temperature": data.temperature}
    bad = torch.zeros(len(data), dtype=torch.bool, device="cpu")
    where = []
    for name, t in fields.items():
        if t is None:
            continue
        b = ~torch.isfinite(t.reshape(len(data), -1)).all(-1)
        if bool(b.any()):
            where.append(name)
            bad |= b
    if bool(bad.any()):
        rows = [data.rows[i] for i in bad.nonzero()[:, 0].tolist()]
        shown = f"{rows[:20]}" + (f" (and {len(rows) - 20} more)" if len(rows) > 20 else "")
        raise ValueError(f"{option} {path}: rows {shown} of {len(data)} hold non-finite values (NaN/Inf) in "
                         f"{', '.join(where)}; remove or fix those samples")
    return data


def _check_data_joints(chain, data, q: torch.Tensor, warnings: list) -> bool:
    """Radians in the ``*_deg`` columns and joints past their limits of a torchcal CSV (warnings), in the
    file's degrees and rows; whether the file was checked (else ``calibrate`` checks the readings)."""
    import torch

    if not data.source.lower().endswith(".csv") or data.meta.get("prismatic"):
        return False
    cols = data.meta.get("columns") or []
    names = chain.meta.get("joints")
    order = list(names) if names and all(n in data.joint_names for n in names) else list(data.joint_names)
    deg_cols = [f"{n}_deg" for n in order]
    if not all(c in cols for c in deg_cols):
        return False
    checks = _PoseChecks(data.source, deg_cols, chain)
    q_deg = torch.rad2deg(q)
    checks.update(q_deg)
    if checks.first_outside is not None and data.rows:  # the file's row numbers
        r, j, v, lo, hi = checks.first_outside
        checks.first_outside = (data.rows[r - 1], j, v, lo, hi)
    checks.report(warnings)
    return True


def _large_length_errors(chain, model, names, values) -> list[str]:
    """Identified length errors above 50 mm or above 25 % of their elementary's nominal length."""
    nominal = {e.error: e.nominal for e in chain.elementaries if e.error is not None}
    out = []
    for n, v in zip(names, values):
        if model.param_units[model.names.index(n)] != "m" or model.block_of(n).role != "geometry":
            continue
        L = abs(nominal.get(n, 0.0))
        if abs(v) > 0.05:
            out.append(f"identified length error {n} = {v * 1e3:.3f} mm is above 50 mm; check the robot model and "
                       "the units of the data")
        elif L > 0 and abs(v) > 0.25 * L:
            out.append(f"identified length error {n} = {v * 1e3:.3f} mm is {abs(v) / L:.0%} of its nominal length "
                       f"{L * 1e3:.3f} mm (more than 25 %); check the robot model and the units of the data")
    return out


@dataclass
class _CalibrateInputs:
    """Everything ``calibrate`` reads, read and checked before any fitting."""

    chain: object
    data: object
    validation: object
    evals: list  # (Measurements, reregister)
    q_predict: object  # (N, n) rad or None
    tool: object  # (K, 3) m the user gave, or None
    regularization: object  # float or "cv"
    warnings: list
    check_readings: bool  # the readers did not check the readings against the joint limits


def _check_evaluation(chain, data, ev, rereg: bool, spec: str, warnings: list) -> None:
    """An --evaluate file must be usable on the model calibrated from ``data``: same kind of measurement,
    the robot's joints, and -- with @register -- enough samples for the instrument frame's 6 parameters."""
    from .calibrate import joint_readings

    ev.check_same_kind(data, f"--evaluate {spec}", f"evaluate a model calibrated on the {data.kind} data of --data")
    joint_readings(chain, ev)
    if rereg:
        rows = len(ev) * (6 if ev.kind == "pose" else 3 * ev.n_markers)
        if rows <= 6 or (ev.kind != "pose" and len(ev) * ev.n_markers < 3):
            raise ValueError(f"--evaluate {spec}@register: {len(ev)} sample(s) give {rows} equations; re-registering "
                             "the instrument frame (6 parameters) needs more: give at least 3 samples")
        if len(ev) < 3 or rows - 6 <= 3:
            warnings.append(f"--evaluate {spec}@register: re-registering the instrument frame on {len(ev)} sample(s) "
                            f"leaves {rows - 6} residual degrees of freedom: the error reported there is mostly "
                            "absorbed by the registration, not a held-out error")


def _calibrate_inputs(args) -> _CalibrateInputs:
    import torch

    from .calibrate import joint_readings

    for option, path in (("--out", args.out), ("--predict-out", args.predict_out if args.predict else None),
                         ("--urdf-out", args.urdf_out)):
        check_output_path(option, path)
    reg = args.regularization if args.regularization is not None else ("cv" if args.validate else "0")
    if reg != "cv":
        try:
            reg = float(reg)
        except ValueError:
            raise ValueError(f"--regularization must be a weight >= 0 or cv, got {reg!r}") from None
        if not (reg >= 0 and math.isfinite(reg)):
            raise ValueError(f"--regularization must be a weight >= 0 or cv, got {args.regularization!r}")
    if args.max_iter < 1:
        raise ValueError(f"--max-iter must be at least 1, got {args.max_iter}")
    marker = _marker(args)
    _check_robot_file(args)
    chain = _chain_for_data(args)
    warnings: list = []  # every reader's warnings reach RESULT.json too
    data = _read_data("--data", args.data, warnings)
    if marker is not None and data.kind != "point":
        raise ValueError(f"--marker-mm is the tool point of point data; --data {args.data} holds {data.kind} "
                         "measurements, whose tool comes from the file (a probe frame or a marker body)")
    for k in args.drift or ():
        if getattr(data, k, None) is None:
            raise ValueError(f"--drift {k}: --data {args.data} has no per-sample {k} (ipa: measurement_temperature; "
                             "csv: temperature_degC)")
    q = joint_readings(chain, data)
    checked = _check_data_joints(chain, data, q, warnings)
    validation = None
    if args.validate:
        validation = _read_data("--validate", args.validate, warnings)
        validation.check_same_kind(data, f"--validate {args.validate}",
                                   f"validate a calibration on the {data.kind} data of --data")
        joint_readings(chain, validation)
    evals = []
    for item in args.evaluate or []:
        spec, _, flag = item.rpartition("@") if item.endswith("@register") else (item, "", "")
        ev = _read_data("--evaluate", spec, warnings)
        _check_evaluation(chain, data, ev, flag == "register", spec, warnings)
        evals.append((ev, flag == "register"))
    qp = _joint_table(args.predict, chain, warnings) if args.predict else None
    tool = None if marker is None else torch.tensor([marker], dtype=torch.float64, device="cpu")
    return _CalibrateInputs(chain, data, validation, evals, qp, tool, reg, warnings, not checked)


def _calibration_result(args, inp: _CalibrateInputs, cal, rep) -> dict:
    """RESULT.json of a finished fit (the evaluations are added as they are computed)."""
    m, data = cal.model, inp.data
    warnings = inp.warnings + list(cal.warnings)
    M = cal.dof + len(cal.params)
    if cal.dof <= 0:
        warnings.append(f"{M} equations for {len(cal.params)} parameters: no degrees of freedom left, the "
                        "standard deviations are meaningless; measure more poses")
    elif cal.dof < max(10, len(cal.params)):
        warnings.append(f"only {cal.dof} residual degrees of freedom ({M} equations, {len(cal.params)} parameters): "
                        "standard deviations are rough; measure more poses")
    if cal.outliers:
        warnings.append(f"{len(cal.outliers)} sample(s) with residuals far above the fit's (median + 5 MAD): "
                        f"rows {list(cal.outliers)[:20]} of {data.source}")
    warnings += _large_length_errors(inp.chain, m, cal.params, cal.fit.x[0].tolist())
    frames = {k: v.tolist() for k, v in cal.frames().items()}  # instrument_from_base, tool
    return {
        "robot": args.robot, "model": args.model, "data": args.data, "n_points": len(data), "n_params": len(cal.params),
        "status": str(cal.fit.solver.messages[0]), "success": bool(cal.success),
        "n_iter": int(cal.fit.solver.n_iter[0]),
        "rms_residual_mm": float(cal.fit.rms_residual[0]) * 1e3, "dof": cal.dof,
        "regularization": cal.regularization, "cross_validation": [{"weight": w, "mean_error_mm": e * 1e3} for w, e in cal.cv],
        "params": [{"name": n, "value": v, "sd": None if sd != sd else sd,
                    "unit": m.param_units[m.names.index(n)], "block": m.block_of(n).label}
                   for n, v, sd in zip(cal.params, cal.fit.x[0].tolist(), cal.sd.tolist())],
        "errors": m.as_dict(cal.x),
        "frames": {"instrument_from_base": frames.get("instrument_from_base"), "tool": frames.get("tool")},
        "tool_points_mm": (cal.tool_points() * 1e3).tolist() if m.kind != "pose" else None,
        "terms": [type(t).__name__ for t in m.terms],
        "selection": _selection_summary(getattr(cal, "selection", None)),
        "dependencies": [list(g) for g in cal.reduction.groups] if cal.reduction is not None else [],
        "outliers": {"rows": list(cal.outliers), "rule": "residual > median + 5 x 1.4826 MAD"},
        "warnings": warnings,
        "identifiability": rep.to_dict(),
        "fixed_points": _fixed_point_summary(cal) if data.kind == "fixed_point" else None,
        "evaluations": [],
    }


def _fixed_point_summary(cal) -> dict:
    """RESULT.json's ``fixed_points``: what fixed-point data held and what they could not tell."""
    d = cal.data
    return {"n_points": d.n_points, "n_distances": len(d.distances),
            "distances_mm": [{"a": d.point_labels[i], "b": d.point_labels[j], "distance_mm": v * 1e3}
                             for i, j, v in d.distances],
            "unobserved": list(cal.reduction.unobserved) if cal.reduction is not None else [],
            "negligible": list(cal.reduction.negligible) if cal.reduction is not None else [],
            "note": "the fixed points are eliminated (never robot parameters); 'unobserved' parameters move "
                    "nothing the data see (the base frame's gauge), 'negligible' ones by less than 1e-4 of the "
                    "strongest; both keep their nominal values"}


@dataclass(frozen=True)
class _FitReport:
    """The identifiability of a fit where no second analysis on the data exists (fixed-point data): the
    fit's own scaled condition number and rank, and the reduction."""

    cond_scaled: float
    fields: dict

    def to_dict(self) -> dict:
        return {"cond_scaled": self.cond_scaled, **self.fields}


def _fit_report(cal) -> _FitReport:
    cond = float(cal.fit.cond_scaled[0])
    red = cal.reduction.to_dict() if cal.reduction is not None else {}
    return _FitReport(cond, {"rank": int(cal.fit.rank[0]), "scaling": "jac", "reduction": red})


def _predicted_csv(m, q, x) -> str:
    """What the calibrated model predicts at ``q``, mm in the instrument frame: ``x_mm,y_mm,z_mm`` for a
    point or a probe's origin, ``marker<k>_x_mm ...`` for each point of a marker body."""
    import io

    pred = m.predict(q, x)
    pts = pred[..., :3, 3][:, None] if m.kind == "pose" else pred  # (N, K, 3)
    K = pts.shape[1]
    cols = ["x_mm", "y_mm", "z_mm"] if m.kind != "markers" else \
        [f"marker{k + 1}_{a}_mm" for k in range(K) for a in "xyz"]
    buf = io.StringIO()
    buf.write(",".join(cols) + "\n")
    for row in (pts.reshape(len(q), -1) * 1e3).tolist():
        buf.write(",".join(f"{v:.9f}" for v in row) + "\n")
    return buf.getvalue()


def _fleet_specs(specs: Sequence[str]) -> list[str]:
    """The units of ``--data`` given once per unit, or once as a ``mukca:`` folder of units."""
    from .readers.mukca import unit_folders

    if len(specs) == 1:
        fmt, _, path = _data_spec(specs[0], "--data").partition(":")
        if fmt == "mukca" and Path(path).is_dir() and not any(Path(path).glob("hole_*.csv")) and \
                not any(p.is_dir() and any(p.glob("hole_*.csv")) for p in Path(path).iterdir()):
            return [f"mukca:{u}" for u in unit_folders(path)]
    return list(specs)


def _cmd_calibrate(args) -> int:
    specs = _fleet_specs(args.data)
    if len(specs) > 1:
        return _cmd_calibrate_fleet(args, specs)
    args.data = specs[0]
    return _cmd_calibrate_unit(args)


def _cmd_calibrate_fleet(args, specs: list[str]) -> int:
    """``calibrate`` of several units of one robot from fixed-point data, in one batch (:mod:`torchcal.fleet`)."""
    from .calibrate import joint_readings
    from .evaluate import evaluate
    from .fleet import calibrate_fleet

    given = {"--validate": args.validate, "--evaluate": args.evaluate, "--predict": args.predict,
             "--robust": args.robust, "--drift": args.drift, "--term": args.term, "--marker-mm": args.marker_mm,
             "--regularization": args.regularization}
    bad = [k for k, v in given.items() if v]
    if bad:
        raise ValueError(f"{', '.join(bad)}: not supported for a fleet ({len(specs)} units); calibrate one unit "
                         "with them, or the fleet without")
    if args.model not in ("offsets", "geometric", "physical"):
        raise ValueError(f"--model {args.model}: a fleet takes offsets, geometric or physical")
    check_output_path("--out", args.out)
    if args.urdf_out and Path(args.urdf_out).exists() and not Path(args.urdf_out).is_dir():
        raise ValueError(f"--urdf-out {args.urdf_out}: a fleet writes one URDF per unit into a folder; this is a file")
    _check_robot_file(args)
    chain = _chain_for_data(args)
    warnings: list = []
    units = [_read_data("--data", spec, warnings) for spec in specs]
    for spec, d in zip(specs, units):
        if d.kind != "fixed_point":
            raise ValueError(f"--data {spec}: {d.kind} data; a fleet is calibrated from fixed-point data (mukca, or a "
                             "CSV with a point_id column), whose units share no instrument frame")
        joint_readings(chain, d)
    names = _unit_names(specs)
    fl = calibrate_fleet(chain, units, args.model, names=names, prior=args.fleet_prior, max_iter=args.max_iter)
    table = fl.table()
    result = {"robot": args.robot, "model": args.model, "data": specs, "fleet_prior": fl.prior,
              "success": all(u.success for u in fl.units), "units": [], "parameters": table.to_dict("records"),
              "varying": sorted(set(table.parameter[table.varies == True])),  # noqa: E712 (None: unknown)
              "warnings": warnings}
    for name, spec, cal, w in zip(names, specs, fl.units, fl.prior_weight.tolist()):
        summ = evaluate(cal, cal.data).summary()
        result["units"].append({
            "name": name, "data": spec, "n_samples": len(cal.data), "n_params": len(cal.params),
            "success": bool(cal.success), "status": str(cal.fit.solver.messages[0]),
            "n_iter": int(cal.fit.solver.n_iter[0]), "rms_residual_mm": float(cal.fit.rms_residual[0]) * 1e3,
            "prior_weight": w, "consistency_rms_mm": summ["consistency_rms_mm"],
            "distance_error_mm": summ["distance_error_mm"], "warnings": list(cal.warnings),
            "params": [{"name": n, "value": v, "sd": None if sd != sd else sd} for n, v, sd in
                       zip(cal.params, cal.x[[cal.model.names.index(n) for n in cal.params]].tolist(), cal.sd.tolist())],
            "unobserved": list(cal.reduction.unobserved), "negligible": list(cal.reduction.negligible)})
    urdfs = []
    if args.urdf_out:
        from .builders import export_urdf

        Path(args.urdf_out).mkdir(parents=True, exist_ok=True)
        for name, cal, entry in zip(names, fl.units, result["units"]):
            path = str(Path(args.urdf_out) / f"{name}.urdf")
            urdf = export_urdf(cal.model, cal.x)
            entry["urdf"] = {"path": path, "tool_links": list(urdf.tool_links), "not_exported": list(urdf.not_exported)}
            urdfs.append(("--urdf-out", path, urdf.text))
    failed = _write_outputs([("--out", args.out, json.dumps(result, indent=1))] + urdfs)
    for w in warnings:
        print(f"warning: {w}", file=sys.stderr)
    print(f"fleet of {len(units)} ({args.model}{', shared prior' if fl.prior else ''}): wrote {args.out}")
    for e in result["units"]:
        print(f"  {e['name']}: {e['n_params']} parameters from {e['n_samples']} samples, consistency rms "
              f"{e['consistency_rms_mm']:.3f} mm, distance error {e['distance_error_mm']:.3f} mm; {e['status']}")
    if result["varying"]:
        print(f"  varying between the units (spread > 2 x their own sd): {', '.join(result['varying'])}")
    for f in failed:
        print(f"torchcal calibrate: error: could not write {f}", file=sys.stderr)
    return 2 if failed else (0 if result["success"] else 1)


def _unit_names(specs: Sequence[str]) -> list[str]:
    """Unit names from the data paths (the last path part), made unique with a counter where two agree."""
    names = [Path(s.partition(":")[2] if ":" in s else s).stem or f"unit{i + 1}" for i, s in enumerate(specs)]
    seen: dict[str, int] = {}
    out = []
    for n in names:
        seen[n] = seen.get(n, 0) + 1
        out.append(n if names.count(n) == 1 else f"{n}_{seen[n]}")
    return out


def _cmd_calibrate_unit(args) -> int:
    from dataclasses import replace

    import torch

    from .calibrate import calibrate, joint_readings
    from .evaluate import evaluate
    from .identifiability import identifiability

    inp = _calibrate_inputs(args)
    with warnings_module.catch_warnings(record=True) as caught:  # calibrate's warnings are in cal.warnings
        warnings_module.simplefilter("always")
        cal = calibrate(inp.chain, inp.data, args.model, regularization=inp.regularization, validation=inp.validation,
                        robust=args.robust, tool=inp.tool, scalars=tuple(args.drift or ()), max_iter=args.max_iter,
                        terms=tuple(args.term or ()),
                        check_readings=inp.check_readings)
    inp.warnings += [str(w.message) for w in caught if str(w.message) not in cal.warnings]
    m = cal.model
    # the analysis at the solution on the fit's own column scale: its cond_scaled is the fit's (one number
    # per name), and it adds the weakest directions, the dependencies and the pruning
    rep = _fit_report(cal) if inp.data.kind == "fixed_point" else \
        dataclasses.replace(identifiability(m, joint_readings(inp.chain, inp.data), cal.params, errors=cal.x,
                                            scale=cal.fit.scale[0]), scaling="jac (the fit's, at its start)")
    result = _calibration_result(args, inp, cal, rep)
    failed = _write_outputs([("--out", args.out, json.dumps(result, indent=1))])  # the fit is safe from here on
    if failed:
        print(f"torchcal calibrate: error: could not write {failed[0]}", file=sys.stderr)
        return 2
    outputs, failed_evals = [], []
    for ev_data, rereg in inp.evals:
        try:
            ev = evaluate(cal, ev_data, reregister=rereg)
        except (ValueError, RuntimeError) as exc:  # the fit is saved; the others are still evaluated
            result["evaluations"].append({"path": ev_data.source, "error": str(exc)})
            failed_evals.append(f"--evaluate {ev_data.source}: {exc}")
            continue
        entry = ev.summary()
        if ev_data.kind == "fixed_point":  # before calibration: the nominal robot on the same data
            before = evaluate(replace(cal, x=torch.zeros_like(cal.x)), ev_data).summary()
            entry["nominal"] = {k: before[k] for k in ("consistency_rms_mm", "consistency_max_mm", "distance_error_mm",
                                                       "distance_max_mm")}
        if ev_data.kind == "markers":  # each point of the body, in the file's order (e.g. BL, BR, TR, TL)
            entry["per_point_rms_mm"] = [float(c) * 1e3 for c in ev.position_error.pow(2).mean(0).sqrt()]
        result["evaluations"].append(entry)
    if inp.q_predict is not None:
        outputs.append(("--predict-out", args.predict_out, _predicted_csv(m, inp.q_predict, cal.x)))
    if args.urdf_out:
        from .builders import export_urdf

        urdf = export_urdf(m, cal.x)
        result["urdf"] = {"path": args.urdf_out, "tool_links": list(urdf.tool_links),
                          "instrument_link": urdf.instrument_link, "base_link": urdf.base_link,
                          "not_exported": list(urdf.not_exported)}
        if urdf.not_exported:
            result["warnings"].append(f"--urdf-out {args.urdf_out}: the URDF holds the geometry only; the error "
                                      f"term(s) {list(urdf.not_exported)} cannot be written in a URDF, so its "
                                      "predictions leave them out")
        outputs.append(("--urdf-out", args.urdf_out, urdf.text))
    failed = _write_outputs(outputs + [("--out", args.out, json.dumps(result, indent=1))])
    for w in result["warnings"]:
        print(f"warning: {w}", file=sys.stderr)
    print(f"{args.model}: {len(cal.params)} parameters from {len(inp.data)} samples: rms residual "
          f"{result['rms_residual_mm']:.4f} mm, cond {rep.cond_scaled:.3g}; {result['status']} "
          f"({result['n_iter']} iterations); wrote {args.out}")
    if cal.cv:
        on = f"the validation data {inp.validation.source}" if inp.validation is not None else "5-fold cross-validation"
        print(f"  regularisation: prior weight {cal.regularization:g} chosen by {on}")
    for e in result["evaluations"]:
        if "error" in e:
            continue
        if "consistency_rms_mm" in e:
            d = e["distance_error_mm"]
            n = e["nominal"]
            print(f"  {e['path']}: per-point consistency rms {n['consistency_rms_mm']:.3f} -> "
                  f"{e['consistency_rms_mm']:.3f} mm (worst point {e['consistency_max_mm']:.3f}), distance error " +
                  ("-" if d is None else f"{n['distance_error_mm']:.3f} -> {d:.3f} mm"))
            continue
        print(f"  {e['path']}{' (re-registered)' if e['reregistered'] else ''}: mean {e['position_mean_mm']:.3f} mm, "
              f"rms {e['position_rms_mm']:.3f}, max {e['position_max_mm']:.3f}" +
              (f", rotation mean {e['rotation_mean_deg']:.4f} deg" if "rotation_mean_deg" in e else ""))
    for f in failed:
        print(f"torchcal calibrate: error: could not write {f}", file=sys.stderr)
    for f in failed_evals:
        print(f"torchcal calibrate: error: {f} (RESULT.json holds the fit)", file=sys.stderr)
    if failed or failed_evals:
        return 2
    return 0 if result["success"] else 1


def _selection_summary(selection) -> dict | None:
    """What the hybrid model's cross-validated selection kept, as plain JSON (None for other models)."""
    if not selection:
        return None
    keep = ("physical", "learned", "learned_off_reason", "terms", "baseline_cv_mm")
    out = {k: selection.get(k) for k in keep if k in selection}
    for k in ("physical_cv", "learned_cv"):
        if k in selection:
            out[k] = [{a: (float(b) if isinstance(b, float) else b) for a, b in row.items()} for row in selection[k]]
    return json.loads(json.dumps(out, default=str))


def _chain_for_data(args):
    """The robot chain ending at the tip / flange (no tool link: the measurement setup holds it)."""
    from .builders import load_robot
    from .robots import puma560

    if _is_puma(args):
        return puma560(eq25=args.eq25, tool="flange")
    return load_robot(args.robot, tip=args.tip, with_tool=False)


def _drawn_text(q, idx) -> str:
    """Drawn design candidates: torchcal's CSV ``row, q1_deg..qn_deg`` (1-based candidate rows)."""
    import pandas as pd
    import torch

    cols = {"row": [i + 1 for i in idx]}
    deg = torch.rad2deg(q[idx])
    for j in range(q.shape[1]):
        cols[f"q{j + 1}_deg"] = deg[:, j].tolist()
    return pd.DataFrame(cols).to_csv(index=False, float_format="%.10g")


def _selected_bytes(fmt, data, idx, warnings: list) -> bytes:
    """The selected rows of a data file in the file's own format (``calibrate --data`` takes it): the
    header line and the selected lines of the file itself, byte for byte (every column, the file's
    numbers and line ends). Checked by reading them back; where the lines cannot be matched to the
    samples (a quoted cell over several lines), the rows are written by the format's writer instead,
    with a warning."""
    import tempfile
    from dataclasses import replace
    from pathlib import Path

    import torch

    from . import readers
    from .measurements import DataWarning

    sub = data.subset(idx)
    src = Path(data.source)
    lines = [line for line in src.read_bytes().splitlines(keepends=True) if line.strip()]
    with tempfile.TemporaryDirectory(prefix="torchcal-design-") as tmp:
        if len(lines) == len(data) + 1:
            eol = lines[0][len(lines[0].rstrip(b"\r\n")):] or b"\n"
            text = b"".join(line if line.endswith((b"\n", b"\r")) else line + eol
                            for line in [lines[0]] + [lines[i + 1] for i in idx])
            check = Path(tmp) / src.name
            check.write_bytes(text)
            with warnings_module.catch_warnings():
                warnings_module.simplefilter("ignore", DataWarning)
                back = readers.read_measurements(f"{fmt}:{check}")
            if torch.equal(back.q, sub.q) and torch.equal(back.positions, sub.positions):
                return text
        _warn(f"{src}: the selected rows could not be matched to the file's lines; they are written by torchcal's "
              f"{fmt} writer (numbers re-serialised, columns the format does not read left out)", warnings)
        meta = dict(sub.meta)
        goal = meta.get("goal")
        if goal is not None and len(goal) == len(data):
            meta["goal"] = torch.as_tensor(goal, device="cpu")[torch.as_tensor(idx, device="cpu")]
        out = Path(tmp) / "out" / src.name
        out.parent.mkdir()
        readers.write_measurements(replace(sub, meta=meta, tool_nominal=None), f"{fmt}:{out}")
        return out.read_bytes()


def _design_tool_file(fmt: str, candidates: str, out: str):
    """IPA candidates: the ``Trafo_TM_F_init.txt`` next to them must sit next to ``--out`` too (the
    reader takes the probe frame from there): ``(option, path, bytes)`` to write, or None. A different
    one already in the out folder is refused before the work (never overwritten)."""
    from pathlib import Path

    if fmt != "ipa":
        return None
    from .readers.ipa import TOOL_FILE

    src = Path(candidates).parent / TOOL_FILE
    dst = Path(out).parent / TOOL_FILE
    if src.exists() and dst.exists() and src.resolve() == dst.resolve():
        return None
    if src.is_file():
        content = src.read_bytes()
        if dst.exists():
            if dst.is_file() and dst.read_bytes() == content:
                return None
            raise ValueError(f"--out {out}: {dst} exists and differs from the candidates' {src} (the ipa reader takes "
                             "the probe frame from the file next to the data); choose another folder or remove it")
        return ("--out (its probe frame)", str(dst), content)
    if dst.exists():
        raise ValueError(f"--out {out}: {dst} exists, but the candidates {candidates} have no {TOOL_FILE}: the selected "
                         "rows would be read with that probe frame; choose another folder or remove it")
    return None


def _design_joint_checks(chain, data, q, warnings: list) -> None:
    """The candidates' joint readings checked as calibrate's are (warnings, naming file, row, line and
    column): radians in the ``*_deg`` columns of a torchcal CSV, and readings past the robot's joint
    limits, in the file's own unit (deg, mm, rad or m)."""
    import torch

    cols = data.meta.get("columns") or []
    names = chain.meta.get("joints")
    order = list(names) if names and all(n in data.joint_names for n in names) else list(data.joint_names)
    prismatic = set(data.meta.get("prismatic") or ())
    spec = []  # (column, unit, factor SI -> file unit) per chain joint
    for n in order[: q.shape[1]]:
        if f"{n}_deg" in cols:
            spec.append((f"{n}_deg", "deg", 180.0 / math.pi))
        elif f"{n}_mm" in cols:
            spec.append((f"{n}_mm", "mm", 1e3))
        else:
            spec.append((n, "m" if n in prismatic else "rad", 1.0))
    deg = [j for j, (_, u, _) in enumerate(spec) if u == "deg"]
    if deg:
        checks = _PoseChecks(data.source, [spec[j][0] for j in deg])  # the radians check only
        checks.update(torch.rad2deg(q[:, deg]))
        checks.report(warnings)
    bad = chain.outside_limits(q)
    if bool(bad.any()):
        lim = chain.limits_tensor()
        i, j = (int(v) for v in bad.nonzero()[0])
        col, unit, f = spec[j]
        n = int(bad.sum())
        more = f" ({n - 1} more value(s) outside the limits)" if n > 1 else ""
        _warn(f"{data.source}, row {i + 1} (line {i + 2}): {col} = {float(q[i, j]) * f:g} {unit} is outside the joint "
              f"limits [{round(float(lim[j, 0]) * f, 3):g}, {round(float(lim[j, 1]) * f, 3):g}] {unit}{more}; "
              "selecting anyway", warnings)


def _check_robot_file(args) -> None:
    """``--robot dh:FILE`` / ``urdf:FILE``: the file must exist (refused naming the option, before any work)."""
    from pathlib import Path

    spec = getattr(args, "robot", "puma560") or "puma560"
    kind, sep, path = spec.partition(":")
    if sep and kind in ("dh", "urdf") and not Path(path).is_file():
        raise ValueError(f"--robot {spec}: no such file {path!r}; expected {kind}:FILE."
                         f"{'json' if kind == 'dh' else 'urdf'}")


def _cmd_design(args) -> int:
    import re
    import time
    from pathlib import Path

    from . import design
    from .calibrate import build_model, joint_readings, register
    from .model import as_model
    from .readers import FORMATS

    check_output_path("--out", args.out)
    if args.select < 1:
        raise ValueError(f"--select needs a number K >= 1 of poses to select, got {args.select}")
    if args.test_poses and args.criterion != "test":
        raise ValueError(f"--test-poses is used by --criterion test only (got --criterion {args.criterion}); add "
                         "--criterion test or leave --test-poses out")
    _check_robot_file(args)
    marker = _marker(args)
    t0 = time.perf_counter()
    spec = args.candidates.strip()
    drawn = re.fullmatch(r"[+-]?\d+", spec) is not None
    warnings: list = []
    data = fmt = None
    outputs = []
    if drawn:
        if int(spec) < 1:
            raise ValueError("--candidates needs a number N >= 1 of configurations to draw or FORMAT:PATH of a data "
                             f"file, got {args.candidates!r}")
        chain = _robot(args)
        model = as_model(chain) if args.model == "geometric" else build_model(chain, as_model(chain).setup, args.model)
        q = design.draw_candidates(chain, int(spec), args.seed)
    else:
        spec = _data_spec(spec, "--candidates")
        fmt, _, path = spec.partition(":")
        if not Path(path).is_file():
            raise ValueError(f"--candidates {args.candidates}: no such file; expected FORMAT:PATH of a data file "
                             "(FORMAT csv, ipa or mocap; a bare path is torchcal's CSV) or a number N of "
                             "configurations to draw")
        tool_file = _design_tool_file(fmt, path, args.out)
        if tool_file is not None:
            outputs.append(tool_file)
        data = _read_data("--candidates", spec, warnings)
        if marker is not None and data.kind != "point":
            raise ValueError(f"--marker-mm is the tool point of point data; --candidates {args.candidates} holds "
                             f"{data.kind} measurements, whose tool comes from the file")
        chain = _chain_for_data(args)
        q = joint_readings(chain, data)
        _design_joint_checks(chain, data, q, warnings)
        import torch

        tool0 = None if marker is None else torch.tensor([marker], dtype=torch.float64, device="cpu")
        model = build_model(chain, register(chain, data, q, tool0=tool0), args.model)
    if args.select > q.shape[0]:
        raise ValueError(f"--select {args.select}: more than the {q.shape[0]} candidates of --candidates "
                         f"{args.candidates}; expected K <= {q.shape[0]}")
    test_q = None
    if args.test_poses:
        f, sep, _ = args.test_poses.partition(":")
        if sep and f in FORMATS:
            test_data = _read_data("--test-poses", args.test_poses, warnings)
            test_q = joint_readings(model.chain, test_data)
            _design_joint_checks(model.chain, test_data, test_q, warnings)
        else:
            try:
                test_q = _read_poses(args.test_poses, model.chain.n_joints, model.chain, warnings)
            except FileNotFoundError:
                raise FileNotFoundError(f"--test-poses {args.test_poses}: no such file; expected a CSV "
                                        "q1_deg..qn_deg or FORMAT:PATH of a data file") from None
    d = design.select_poses(model, q, args.select, criterion=args.criterion, test_q=test_q, seed=args.seed)
    idx = list(d.indices)
    if drawn:
        outputs.insert(0, ("--out", args.out, _drawn_text(q, idx)))
        rows = [i + 1 for i in idx]
    else:
        outputs.insert(0, ("--out", args.out, _selected_bytes(fmt, data, idx, warnings)))
        rows = [data.rows[i] for i in idx]
    failed = _write_outputs(outputs)
    seconds = time.perf_counter() - t0
    result = {"criterion": d.criterion, "k": d.k, "value": d.value, "random_value": d.random_value,
              "random_sd": d.random_sd, "rows": rows, "seconds": seconds, "greedy_value": d.greedy_value,
              "n_exchanges": d.n_exchanges, "n_candidates": d.n_candidates, "n_params": len(d.params),
              "model": args.model, "params": list(d.params), "out": str(args.out), "warnings": warnings}
    for w in warnings:
        print(f"warning: {w}", file=sys.stderr)
    if args.json:
        print(json.dumps(result))
    else:
        print(f"{d.criterion}: selected {d.k} of {d.n_candidates} candidates for {len(d.params)} parameters "
              f"({args.model}): value {d.value:.6g} (greedy {d.greedy_value:.6g}, {d.n_exchanges} exchanges; random "
              f"{d.random_value:.6g} +- {d.random_sd:.3g}) in {seconds:.2f} s; "
              f"{'wrote ' + str(args.out) if not failed else 'NOT written'}")
        print("rows: " + " ".join(map(str, rows)))
    if failed:
        for f in failed:
            print(f"torchcal design: error: could not write {f}", file=sys.stderr)
        return 2
    return 0


def add_design_parser(subparsers):
    """Register ``design`` (pose selection, :mod:`torchcal.design`) on an ``argparse`` sub-parsers object."""
    p = subparsers.add_parser("design", help="select the best K of many candidate poses to measure (D-optimal, ...)")
    p.add_argument("--robot", default="puma560", help="puma560 (default), dh:FILE.json or urdf:FILE.urdf")
    p.add_argument("--tip", help="tip link of a URDF robot")
    p.add_argument("--marker-mm", dest="marker_mm", help="tool / marker point X,Y,Z in mm in the tip frame "
                   "(drawn candidates)")
    p.add_argument("--eq25", choices=("z", "y"), default="z", help="reading of eq. 25 for the PUMA (default z)")
    p.add_argument("--candidates", required=True, help="FORMAT:PATH of a data file (csv, ipa, mocap; a bare path is "
                   "torchcal's CSV), or N: draw N configurations uniform inside the joint limits")
    p.add_argument("--select", type=int, required=True, help="K: poses to select")
    p.add_argument("--criterion", default="d", help="d (default) | o1 | o4 | cond | test, or a criterion "
                   "registered with torchcal.design.register_criterion")
    p.add_argument("--test-poses", dest="test_poses", help="for --criterion test: CSV q1_deg..qn_deg or FORMAT:PATH "
                   "(default: the candidates)")
    p.add_argument("--model", choices=("geometric", "physical"), default="geometric",
                   help="model designed for, data-file candidates (default geometric)")
    p.add_argument("--seed", type=int, default=0, help="seed of the drawn candidates and the random baseline")
    p.add_argument("--out", required=True, help="selected poses: the candidates' format, or CSV q1_deg..qn_deg")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=_cmd_design)
    return p


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="torchcal", description="Robot kinematic calibration in PyTorch.")
    sub = ap.add_subparsers(dest="command", metavar="COMMAND")

    def robot_args(p):
        p.add_argument("--eq25", choices=("z", "y"), default="z", help="reading of eq. 25 for the PUMA (default z)")
        p.add_argument("--robot", default="puma560", help="puma560 (default), dh:FILE.json or urdf:FILE.urdf")
        p.add_argument("--tip", help="tip link of a URDF robot")
        p.add_argument("--marker-mm", dest="marker_mm", help="tool / marker point X,Y,Z in mm in the tip frame")

    p = sub.add_parser("fk", help="TCP positions (mm) of the PUMA-560 model at given poses")
    p.add_argument("--poses", required=True, help="CSV with columns q1_deg..q6_deg")
    p.add_argument("--errors", help="JSON {parameter: value in m or rad}; missing names are zero")
    p.add_argument("--out", help="write the CSV here (default: stdout)")
    p.add_argument("--chunk-rows", dest="chunk_rows", type=int, default=100_000,
                   help="poses read, computed and written at a time (100000)")
    robot_args(p)
    p.set_defaults(func=_cmd_fk)

    p = sub.add_parser("identifiability", help="is my pose set good? rank, condition, weakest parameters, pruning")
    p.add_argument("--poses", required=True, help="CSV with columns q1_deg..q6_deg")
    p.add_argument("--data", choices=("position", "pose", "flange"), default="position")
    p.add_argument("--errors", help="linearise at this robot: JSON {parameter: value in m or rad}")
    p.add_argument("--scaling", choices=("extreme", "jac", "none"), default="extreme")
    p.add_argument("--threshold", type=float, default=100.0, help="condition number to prune below (100)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    robot_args(p)
    p.set_defaults(func=_cmd_identifiability)

    p = sub.add_parser("campaign", help="simulate calibrations: plan, measure, identify, evaluate")
    p.add_argument("--scenario", help="scenario JSON (default: the shipped standard scenario)")
    p.add_argument("--meas", default="S2")
    p.add_argument("--volume", default="V1")
    p.add_argument("--eval", action="append", help="evaluation region(s), repeatable or comma list (E1,E2,E3)")
    p.add_argument("--points", default="32", help="points (a comma list for other robots: 32,64)")
    p.add_argument("--repeats", type=int, default=1)
    p.add_argument("--R-mm", dest="R_mm", type=float, default=None, help="instrument repeatability, mm (0.05)")
    p.add_argument("--models", default=None, help="comma list: 27, 24, pruned, pruned1, 27-dpz3, identifiable, ... "
                   "(default: the scenario's: 27,pruned for the paper's PUMA, identifiable otherwise)")
    p.add_argument("--trials", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--box-mm", dest="box_mm", help="other robots: measure on this box, xmin,xmax,ymin,ymax,zmin,zmax mm "
                   "(default random configurations)")
    p.add_argument("--eval-box-mm", dest="eval_box_mm", help="other robots: evaluate on this box (default random)")
    p.add_argument("--out", help="write the long-format results CSV here")
    p.add_argument("--json", action="store_true")
    robot_args(p)
    p.set_defaults(func=_cmd_campaign)

    p = sub.add_parser("calibrate", help="calibrate your robot from measured data (points, marker bodies, 6D poses)")
    p.add_argument("--data", required=True, action="append",
                   help="FORMAT:PATH with FORMAT csv, ipa (UR10 laser tracker), mocap (TIAGo motion capture) or "
                   "mukca (a ball in sockets, no instrument: a placement folder, a unit's folder of placements, or "
                   "a folder of units = a fleet); a bare path is torchcal's CSV (q1_deg..qn_deg,x_mm,y_mm,z_mm). "
                   "Given once per unit (fixed-point data of one robot model), the units are calibrated as a fleet "
                   "in one batch")
    p.add_argument("--fleet-prior", dest="fleet_prior", action="store_true",
                   help="a fleet: draw each unit toward the other units' mean, the weight chosen by cross-validation "
                   "over its placements (empirical Bayes)")
    p.add_argument("--model", default="geometric", choices=("registration", "offsets", "geometric", "physical", "hybrid"),
                   help="registration | offsets | geometric (default) | physical | hybrid (+ learned terms where CV says they pay)")
    p.add_argument("--validate", help="FORMAT:PATH of held-out data to choose the regularisation on: turns on "
                   "--regularization cv (the prior weight with the lowest error on these data), unless a weight is given")
    p.add_argument("--evaluate", action="append", help="FORMAT:PATH[@register] to evaluate on (repeatable); "
                   "@register re-registers the instrument frame only")
    p.add_argument("--regularization", default=None, help="prior weight toward the nominal, or cv (default 0; "
                   "cv on the --validate data when given)")
    p.add_argument("--robust", choices=("huber", "cauchy"), help="robust loss (iteratively reweighted)")
    p.add_argument("--drift", action="append", choices=("temperature",),
                   help="also identify joint offsets drifting linearly with this measured per-sample scalar")
    p.add_argument("--term", action="append",
                   help="also identify this registered error term with the model (repeatable): thermal = link lengths "
                   "growing linearly with the measured temperature (ipa: measurement_temperature; csv: temperature_degC)")
    p.add_argument("--out", required=True, help="result JSON")
    p.add_argument("--predict", help="CSV of joint readings to predict the measured point(s) at: per joint "
                   "q<j>_deg or <joint>_deg (prismatic: q<j>_mm or <joint>_mm)")
    p.add_argument("--predict-out", dest="predict_out", default="predicted.csv")
    p.add_argument("--urdf-out", dest="urdf_out", help="write the calibrated URDF here (URDF robots): joint origins "
                   "corrected, the measured point(s) and the instrument frame as fixed links named in RESULT.json")
    p.add_argument("--max-iter", dest="max_iter", type=int, default=100,
                   help="Levenberg-Marquardt iterations at most (100); the fit stops earlier at the noise level")
    robot_args(p)
    p.set_defaults(func=_cmd_calibrate)

    p = sub.add_parser("reproduce", help="run the paper's analyses: results, figures, REPORT.md")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--quick", action="store_true", help="few trials (default)")
    mode.add_argument("--full", action="store_true", help="the paper's sweeps at 100 trials a condition")
    p.add_argument("--only", action="append", help="experiment names (repeatable or comma list)")
    p.add_argument("--trials", type=int, default=None, help="trials per condition (overrides the mode)")
    p.add_argument("--out", default="results")
    p.add_argument("--n-jobs", dest="n_jobs", type=int, default=1,
                   help="worker processes for the conditions of every experiment (-1: one per core, one torch "
                        "thread each, what `make run` uses; default 1: in this process)")
    p.add_argument("--backend", choices=("loky", "dask"), default="loky")
    p.add_argument("--scheduler", help="Dask scheduler address (with --backend dask)")
    p.add_argument("--force", action="store_true", help="recompute cached experiments")
    p.add_argument("--experiments", help="folder of experiment scripts (default: the checkout's experiments/)")
    p.set_defaults(func=_cmd_reproduce)

    add_design_parser(sub)

    return ap


class _StderrLog(logging.Handler):
    """torchcal's log lines (what a long step is doing) on the current ``sys.stderr``."""

    def emit(self, record):
        print(f"torchcal: {record.getMessage()}", file=sys.stderr, flush=True)


def _show_progress_log() -> None:
    lg = logging.getLogger("torchcal")
    if not any(isinstance(h, _StderrLog) for h in lg.handlers):
        lg.addHandler(_StderrLog(logging.INFO))
    lg.setLevel(logging.INFO)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the process exit code (2 for bad input, with the reason on stderr)."""
    ap = _parser()
    args = ap.parse_args(_join_negative_values(list(sys.argv[1:] if argv is None else argv)))
    if not getattr(args, "func", None):
        ap.print_help()
        return 0
    if args.command in ("calibrate", "design"):  # their selection loops say what they do
        _show_progress_log()
    try:
        _marker(args)  # --marker-mm checked before anything is read or computed
        return int(args.func(args) or 0)
    except (ValueError, TypeError, KeyError, FileNotFoundError) as exc:
        print(f"torchcal {args.command}: error: {exc}", file=sys.stderr)
        return 2
