"""The model card's schedule comes from the run's log (test venv; no torch)."""

import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import write_card  # noqa: E402

ARGS = "{'run': 'r1', 'steps': 20000, 'batch': 20, 'lr': %s, 'warmup': 100, 'threads': %d, 'seed': 7}"


def _log(tmp_path, starts):
    p = tmp_path / "log.txt"
    lines = []
    for kind, step, lr, threads in starts:
        lines.append(f"# 2026-12-13 13:57:48 {kind} at step {step}, 2000 images, args {ARGS % (lr, threads)}")
        lines.append('{"step": %d, "loss": 1.0}' % (step + 1))
        lines.append(f"# step {step + 50}: index now 4000 images")
    p.write_text("\n".join(lines) + "\n")
    return str(p)


def test_resumes_with_the_same_arguments_are_one_segment_and_a_decay_starts_a_new_one(tmp_path):
    log = _log(tmp_path, [("start", 0, 0.01, 1), ("resume", 50, 0.01, 1), ("resume", 1900, 0.01, 2),
                          ("resume", 4600, 0.001, 2)])
    segs = write_card.run_segments(log, last_step=5200)
    assert [(s["step"], s["lr"], s["threads"]) for s in segs] == [(0, 0.01, 1), (1900, 0.01, 2), (4600, 0.001, 2)]


def test_restarts_after_the_exported_step_are_left_out(tmp_path):
    log = _log(tmp_path, [("start", 0, 0.01, 1), ("resume", 4600, 0.001, 2)])
    segs = write_card.run_segments(log, last_step=4000)
    assert [(s["step"], s["lr"]) for s in segs] == [(0, 0.01)]
