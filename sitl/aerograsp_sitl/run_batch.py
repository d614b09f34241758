"""`sitl/run-batch --trials N --seed S [--base TOML] [--json] [--log-dir DIR] [--resume]`: fly N
randomized grasp trials one after another and report the success rate, the figures' medians and
each failure's reason.

This module owns the batch: deriving each trial's scenario from the base TOML, writing it where it
can be flown alone again, flying it through run_scenario.run (in-process, the same code path as
`sitl/run-scenario`), judging a trial's success, the per-trial log `DIR/trials.jsonl` that
`--resume` continues from, and the batch's summary (text, or one JSON object with --json). Flying
and judging one flight stay in run_scenario.py; the scenario schema stays in scenario.py.

Trial k (0-based) of batch seed S has the seed ``S * 1000 + k`` (so --trials is at most 1000 and
two batch seeds never share a trial). From it (``random.Random``, whose sequence Python keeps
stable) the trial draws, in this order, from the base scenario:

    bottle_tilt_deg  uniform in [-80, 80]: the tilt across the camera's view (about the cube's x),
                     i.e. the bottle's image-plane axis θ = tilt + 90° drawn uniform in [0°, 180°)
                     and clipped to what the world accepts (±80° of tilt: θ in [10°, 170°]).
                     Tilt 0 is an untaped upright bottle, any other a taped one (world.py).
    target_pos_m     the base's ± uniform 0.3 m in x and in y (z, if the base has one, kept)
    vio.latency_ms   uniform in [80, 200]
    light_scale      [vehicle], uniform in [0.5, 1.5]
    floor_rgb        [vehicle], a grey-brown: r in [0.25, 0.75], g and b a little below it,
                     all in [0.25, 0.75]
and sets ``seed`` to the trial's seed and ``name`` to "<base name>-trial<k>"; everything else
(the drop zone included) is the base's. Values are rounded (0.01°, 1 mm, 0.1 ms, 0.001) so the
recorded ones are exactly the flown ones.

Layout of DIR: ``trial-KK/scenario.toml`` (rerun one alone: ``sitl/run-scenario
DIR/trial-KK/scenario.toml``), the trial's flight logs in ``trial-KK/`` beside it, and
``trials.jsonl``: one JSON record per finished trial, appended as soon as it ends, so an
interrupted batch loses at most the trial in flight.

A trial succeeds when the judged outcome is "success" and grasped and dropped_in_zone are both
true. A trial whose flight raises (harness error, bad derived scenario) is a failure with the
exception's text as its reason; it never ends the batch.

Exit status: 0 when the batch ran (whatever its success rate), 2 on bad arguments (the message
names the argument), 130 when interrupted (rerun with --resume).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import random
import re
import shutil
import statistics
import sys
import tempfile
import time
import tomllib
from pathlib import Path

from . import harness, run_scenario
from .scenario import ScenarioError, load_scenario

SITL_DIR = Path(__file__).resolve().parent.parent
DEFAULT_BASE = SITL_DIR / "scenarios" / "grasp-vertical.toml"

SEED_STRIDE = 1000  # trial seed = batch seed * SEED_STRIDE + k: readable, and distinct across batch seeds
MAX_TRIALS = SEED_STRIDE
TILT_RANGE_DEG = (-80.0, 80.0)  # the world's bottle_tilt_deg range (world.py, scenario.py)
POS_SPREAD_M = 0.3
LATENCY_RANGE_MS = (80.0, 200.0)
LIGHT_SCALE_RANGE = (0.5, 1.5)
FLOOR_RGB_RANGE = (0.25, 0.75)
# The figures whose medians the batch reports (run_scenario.GRASP_KEYS' numbers).
MEDIAN_KEYS = ("theta_err_deg", "target_pos_err_cm", "target_abs_err_cm", "mission_time_s")
TRIALS_LOG = "trials.jsonl"


class BatchError(ValueError):
    """A bad argument or an inconsistent log dir: the message names the argument (exit 2)."""


# ---- deriving the trials ------------------------------------------------------------------------

def trial_seed(batch_seed: int, k: int) -> int:
    return batch_seed * SEED_STRIDE + k


def trial_dir_name(k: int) -> str:
    # fixed width, independent of --trials, so a resumed batch with another N finds the same dirs
    return f"trial-{k:02d}"


def draw_trial(seed: int, base_target_pos_m) -> dict:
    """The randomized values of the trial with this seed (see the module doc for the draws)."""
    rng = random.Random(seed)
    tilt_deg = round(rng.uniform(*TILT_RANGE_DEG), 2)
    tilt_deg = min(max(tilt_deg, TILT_RANGE_DEG[0]), TILT_RANGE_DEG[1])
    base = [float(x) for x in base_target_pos_m]
    dx, dy = (rng.uniform(-POS_SPREAD_M, POS_SPREAD_M) for _ in range(2))
    pos = [round(base[0] + dx, 3), round(base[1] + dy, 3)] + base[2:]
    latency_ms = round(rng.uniform(*LATENCY_RANGE_MS), 1)
    light_scale = round(rng.uniform(*LIGHT_SCALE_RANGE), 3)
    lo, hi = FLOOR_RGB_RANGE
    r = rng.uniform(lo, hi)
    g = r * rng.uniform(0.75, 1.0)  # green and blue under red: a warm grey, from grey to brown
    b = g * rng.uniform(0.7, 1.0)
    floor_rgb = [round(min(max(c, lo), hi), 3) for c in (r, g, b)]
    return {"seed": seed, "theta_deg": round(tilt_deg + 90.0, 2), "bottle_tilt_deg": tilt_deg,
            "target_pos_m": pos, "latency_ms": latency_ms, "light_scale": light_scale,
            "floor_rgb": floor_rgb}


def derive_trial(base_data: dict, batch_seed: int, k: int) -> tuple[dict, dict]:
    """(the trial's scenario as TOML data, its drawn values) from the base scenario's TOML data."""
    seed = trial_seed(batch_seed, k)
    data = json.loads(json.dumps(base_data))  # a deep copy of plain TOML data
    vehicle = data.setdefault("vehicle", {})
    drawn = draw_trial(seed, vehicle.get("target_pos_m", [2.0, 0.0]))
    base_name = data.get("name", "batch")
    data["name"] = f"{base_name}-trial{k}"
    data["seed"] = seed
    data["description"] = (f"{data.get('description', base_name)} (run-batch seed {batch_seed}, trial {k}: "
                           f"tilt {drawn['bottle_tilt_deg']}°, cube at {drawn['target_pos_m']}, "
                           f"VIO {drawn['latency_ms']} ms)")
    vehicle["bottle_tilt_deg"] = drawn["bottle_tilt_deg"]
    vehicle["target_pos_m"] = drawn["target_pos_m"]
    vehicle["light_scale"] = drawn["light_scale"]
    vehicle["floor_rgb"] = drawn["floor_rgb"]
    data.setdefault("vio", {})["latency_ms"] = drawn["latency_ms"]
    return data, drawn


# ---- a small TOML writer (tomllib only reads; the scenario files use plain tables and arrays) ----

_BARE_KEY = re.compile(r"^[A-Za-z0-9_-]+$")


def _toml_key(key: str) -> str:
    return key if _BARE_KEY.match(key) else _toml_str(key)


def _toml_str(s: str) -> str:
    # JSON's escapes (\" \\ \n \uXXXX ...) are TOML's; DEL is the one control JSON leaves raw
    return json.dumps(s, ensure_ascii=False).replace("\x7f", "\\u007f")


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            raise TypeError(f"not a finite number: {v!r}")
        return repr(v)
    if isinstance(v, str):
        return _toml_str(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} {v!r} as a TOML value")


def dump_toml(data: dict, header: str = "") -> str:
    """TOML text that tomllib reads back as ``data`` (scalars, arrays, nested tables)."""
    lines = [f"# {line}" if line else "#" for line in header.splitlines()]

    def table(prefix: list[str], d: dict):
        scalars = [(k, v) for k, v in d.items() if not isinstance(v, dict)]
        subs = [(k, v) for k, v in d.items() if isinstance(v, dict)]
        if prefix and (scalars or not subs):
            lines.append("")
            lines.append("[" + ".".join(_toml_key(p) for p in prefix) + "]")
        for k, v in scalars:
            lines.append(f"{_toml_key(k)} = {_toml_value(v)}")
        for k, v in subs:
            table(prefix + [k], v)

    table([], data)
    return "\n".join(lines) + "\n"


# ---- the record log and the summary -------------------------------------------------------------

def load_records(path: Path) -> list[dict]:
    """The trial records in a trials.jsonl; a torn last line (killed while writing) is dropped."""
    if not path.exists():
        return []
    out = []
    for line in path.read_text().splitlines():
        line = line.strip()
        if not line:
            continue
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(rec, dict) and isinstance(rec.get("trial"), int):
            out.append(rec)
    return out


def _median(values) -> float | None:
    vals = [float(v) for v in values if isinstance(v, (int, float)) and not isinstance(v, bool)]
    return round(statistics.median(vals), 2) if vals else None


def summarize(records: list[dict]) -> dict:
    """The batch's figures from its trial records (ordered by trial). theta_err_deg and
    target_pos_err_cm: medians over every trial that has the figure (it closed the gripper);
    mission_time_s: over the successful trials only (a failed mission's time is when it gave up)."""
    recs = sorted(records, key=lambda r: r["trial"])
    ok = [r for r in recs if r.get("success")]
    n = len(recs)
    failures = [{"trial": r["trial"], "seed": r.get("seed"), "reason": r.get("reason") or "(no reason given)",
                 "outcome": r.get("outcome"), "scenario": r.get("scenario"), "log_dir": r.get("log_dir")}
                for r in recs if not r.get("success")]
    every = ("theta_err_deg", "target_pos_err_cm", "target_abs_err_cm")
    medians = {k: _median(r.get(k) for r in recs) for k in every}
    medians["mission_time_s"] = _median(r.get("mission_time_s") for r in ok)
    medians_n = {k: sum(r.get(k) is not None for r in recs) for k in every}
    medians_n["mission_time_s"] = sum(r.get("mission_time_s") is not None for r in ok)
    return {"trials": n, "successes": len(ok), "success_rate": round(len(ok) / n, 4) if n else None,
            "failures": failures, "medians": medians, "medians_n": medians_n,
            "seeds": [r.get("seed") for r in recs], "records": recs}


def _fmt(v, unit: str) -> str:
    return "—" if v is None else f"{v}{unit}"


def format_record(rec: dict, n_trials: int) -> str:
    """One line for a finished trial."""
    # "trial k" is the 0-based index of the trial's name, dir (trial-KK) and seed; [i/N] the count
    head = (f"[{rec['trial'] + 1}/{n_trials}] trial {rec['trial']} seed {rec['seed']}: θ {rec['theta_deg']}° "
            f"(tilt {rec['bottle_tilt_deg']}°), cube {rec['target_pos_m']}, VIO {rec['latency_ms']} ms")
    if rec.get("success"):
        return (f"{head}: success (θ err {_fmt(rec.get('theta_err_deg'), '°')}, target "
                f"{_fmt(rec.get('target_pos_err_cm'), ' cm')}, {_fmt(rec.get('mission_time_s'), ' s')}, "
                f"rt {_fmt(rec.get('realtime_factor'), 'x')})")
    return f"{head}: FAILED ({rec.get('outcome')}): {rec.get('reason')}"


def format_summary(summary: dict) -> str:
    s, m, mn = summary, summary["medians"], summary["medians_n"]
    rate = "—" if s["success_rate"] is None else f"{s['success_rate'] * 100:.1f} %"
    out = [f"{s['successes']}/{s['trials']} trials succeeded ({rate})",
           f"medians: theta_err {_fmt(m['theta_err_deg'], '°')} (n {mn['theta_err_deg']}), "
           f"target_pos_err {_fmt(m['target_pos_err_cm'], ' cm')} (n {mn['target_pos_err_cm']}), "
           f"target_abs_err {_fmt(m['target_abs_err_cm'], ' cm')} (n {mn['target_abs_err_cm']}), "
           f"mission_time {_fmt(m['mission_time_s'], ' s')} (n {mn['mission_time_s']}, successes only)"]
    if s["failures"]:
        out.append(f"failures ({len(s['failures'])}):")
        out += [f"  trial {f['trial']} seed {f['seed']}: {f['reason']}" for f in s["failures"]]
    else:
        out.append("failures: none")
    if s.get("log_dir"):
        out.append(f"logs: {s['log_dir']} (rerun a trial alone: sitl/run-scenario "
                   f"{s['log_dir']}/trial-KK/scenario.toml)")
    return "\n".join(out)


# ---- flying the batch ---------------------------------------------------------------------------

def record_from_result(k: int, drawn: dict, result: dict | None, error: str | None, scenario_path: Path,
                       trial_logs: Path, batch_seed: int, base: str, wall_s: float) -> dict:
    """A trial's record: what was drawn, what the judge said, whether it counts as a success."""
    res = result or {}
    ok = (error is None and res.get("outcome") == "success" and res.get("grasped") is True
          and res.get("dropped_in_zone") is True)
    if error is not None:
        reason, outcome = error, "error"
    elif ok:
        reason, outcome = res.get("reason", ""), "success"
    else:
        outcome = res.get("outcome", "failed")
        reason = res.get("reason") or ""
        if outcome == "success":  # judged a success without the grasp checks: say which is missing
            reason = f"grasped {res.get('grasped')}, dropped_in_zone {res.get('dropped_in_zone')}"
    rec = {"trial": k, **drawn, "success": ok, "outcome": outcome, "reason": reason}
    for key in ("grasped", "dropped_in_zone", "theta_err_deg", "target_pos_err_cm", "target_abs_err_cm",
                "mission_time_s", "realtime_factor", "judged"):
        rec[key] = res.get(key)
    rec.update({"scenario": str(scenario_path), "log_dir": str(trial_logs), "wall_s": round(wall_s, 1),
                "batch_seed": batch_seed, "base": base})
    return rec


def run_batch(base_path, trials: int, batch_seed: int, log_dir=None, resume: bool = False,
              fly=None, progress=None, min_realtime_factor: float | None = None,
              daemon_bin: str | None = None) -> dict:
    """Fly the batch (``fly`` = run_scenario.run, replaceable for the tests) and return the summary.

    ``progress(line)`` gets one line per trial as it finishes. Raises BatchError on bad arguments
    or a log dir that does not belong to this batch."""
    fly = fly or run_scenario.run
    progress = progress or (lambda line: None)
    if not 1 <= trials <= MAX_TRIALS:
        raise BatchError(f"argument --trials: must be in 1..{MAX_TRIALS} (trial seeds are "
                         f"seed*{SEED_STRIDE}+k), got {trials}")
    if batch_seed < 0:
        raise BatchError(f"argument --seed: must be >= 0, got {batch_seed}")
    if resume and not log_dir:
        raise BatchError("argument --resume: needs --log-dir (the directory of the batch to resume)")
    base = Path(base_path)
    try:
        base_scenario = load_scenario(base)
        base_data = tomllib.loads(base.read_text())
    except ScenarioError as e:
        raise BatchError(f"argument --base: {e}") from None
    if base_scenario.mission["kind"] != "grasp":
        raise BatchError(f"argument --base: {base} is mission kind {base_scenario.mission['kind']!r}; "
                         f"a batch flies grasp trials (kind \"grasp\")")
    base_id = str(base.resolve())
    logs = Path(log_dir) if log_dir else Path(tempfile.mkdtemp(prefix="aerograsp-batch-"))
    logs.mkdir(parents=True, exist_ok=True)
    log_file = logs / TRIALS_LOG
    progress(f"batch {base_scenario.name} seed {batch_seed}, {trials} trial(s): logs in {logs}")
    records = load_records(log_file)
    if records and not resume:
        raise BatchError(f"argument --log-dir: {log_file} already has {len(records)} trial(s); "
                         f"pass --resume to continue that batch, or another --log-dir")
    for rec in records:
        if rec.get("seed") != trial_seed(batch_seed, rec["trial"]) or rec.get("base") != base_id:
            raise BatchError(f"argument --resume: {log_file} is another batch's (trial {rec['trial']}: seed "
                             f"{rec.get('seed')}, base {rec.get('base')}); this one is --seed {batch_seed}, "
                             f"--base {base_id}")
    done = {}
    for rec in records:
        done[rec["trial"]] = rec  # a trial logged twice: the later record
    if resume:
        # rewrite the log without a torn line, so the next append starts on a line of its own
        tmp = log_file.with_suffix(".jsonl.tmp")
        tmp.write_text("".join(json.dumps(r) + "\n" for r in done.values()))
        os.replace(tmp, log_file)
        for k in sorted(done):
            if k < trials:
                progress(f"(from {TRIALS_LOG}) " + format_record(done[k], trials))
    for k in range(trials):
        if k in done:
            continue
        data, drawn = derive_trial(base_data, batch_seed, k)
        tdir = logs / trial_dir_name(k)
        if tdir.exists():
            shutil.rmtree(tdir)  # an interrupted trial's partial logs: it is flown again from scratch
        tdir.mkdir(parents=True)
        scenario_path = tdir / "scenario.toml"
        scenario_path.write_text(dump_toml(data, header=(
            f"Generated by sitl/run-batch from {base_id}: seed {batch_seed}, trial {k} (trial seed "
            f"{drawn['seed']}).\nθ {drawn['theta_deg']}° (tilt {drawn['bottle_tilt_deg']}°), cube at "
            f"{drawn['target_pos_m']}, VIO {drawn['latency_ms']} ms, light {drawn['light_scale']}, "
            f"floor {drawn['floor_rgb']}.\nRerun it alone: sitl/run-scenario {scenario_path}")))
        t0 = time.monotonic()
        result, error = None, None
        try:
            kwargs = {"log_dir": str(tdir), "daemon_bin": daemon_bin}
            if min_realtime_factor is not None:
                kwargs["min_realtime_factor"] = min_realtime_factor
            result = fly(str(scenario_path), **kwargs)
        except Exception as e:  # noqa: BLE001 - a trial's harness error is that trial's failure, not the batch's
            error = f"{type(e).__name__}: {e}"
        rec = record_from_result(k, drawn, result, error, scenario_path, tdir, batch_seed, base_id,
                                 time.monotonic() - t0)
        with open(log_file, "a") as f:
            f.write(json.dumps(rec) + "\n")
            f.flush()
            os.fsync(f.fileno())
        done[k] = rec
        progress(format_record(rec, trials))
    summary = summarize([done[k] for k in range(trials) if k in done])
    summary.update({"batch_seed": batch_seed, "base": base_id, "log_dir": str(logs)})
    return summary


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="run-batch", description="fly N randomized grasp trials and report "
                                 "the success rate, the figures' medians and each failure's reason")
    ap.add_argument("--trials", type=int, required=True, help=f"number of trials (1..{MAX_TRIALS})")
    ap.add_argument("--seed", type=int, required=True, help=f"batch seed (>= 0); trial k's seed is "
                    f"seed*{SEED_STRIDE}+k")
    ap.add_argument("--base", default=str(DEFAULT_BASE), help="the grasp scenario the trials are drawn "
                    "from (default: sitl/scenarios/grasp-vertical.toml)")
    ap.add_argument("--json", action="store_true", help="print one JSON object (per-trial lines go to stderr)")
    ap.add_argument("--log-dir", help="the batch's directory (default: a new temp dir): trial-KK/ and trials.jsonl")
    ap.add_argument("--resume", action="store_true", help="continue the batch in --log-dir: skip the trials "
                    "already in its trials.jsonl")
    ap.add_argument("--min-realtime-factor", type=float, help="judge flights down to this real-time factor "
                    "instead of the scenario's floor (as the end-to-end tests do on a slow machine)")
    ap.add_argument("--daemon", help="daemon binary (default: target/release/aerograsp or $AEROGRASP_BIN)")
    try:
        args = ap.parse_args(argv)
    except SystemExit as e:  # argparse has printed its message (naming the argument); 0 for --help
        return e.code if isinstance(e.code, int) else 2
    if args.min_realtime_factor is not None and not (0 < args.min_realtime_factor <= 10):
        print(f"run-batch: argument --min-realtime-factor: must be in (0, 10], got {args.min_realtime_factor}",
              file=sys.stderr)
        return 2
    # with --json stdout carries the one object only: progress and anything a flight prints go to stderr
    out = sys.stderr if args.json else sys.stdout

    def progress(line):
        print(line, file=out, flush=True)

    quiet = contextlib.redirect_stdout(sys.stderr) if args.json else contextlib.nullcontext()
    try:
        with quiet:
            summary = run_batch(args.base, args.trials, args.seed, args.log_dir, args.resume, progress=progress,
                                min_realtime_factor=args.min_realtime_factor, daemon_bin=args.daemon)
    except BatchError as e:
        print(f"run-batch: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        where = f" --log-dir {args.log_dir}" if args.log_dir else " --log-dir DIR (the dir printed above)"
        print(f"run-batch: interrupted; finished trials are in trials.jsonl, continue with the same "
              f"arguments and --resume{where}", file=sys.stderr)
        return 130
    if args.json:
        print(json.dumps(summary))
    else:
        print(format_summary(summary))
    return 0


if __name__ == "__main__":
    harness.exit_on_sigterm()
    sys.exit(main())
