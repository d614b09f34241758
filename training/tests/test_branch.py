"""branch.py keeps a parent's log up to the branch step, so the card's schedule stays right."""

import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import branch  # noqa: E402

LOG = [
    "# 2026-12-13 19:14:41 resume at step 9174, 22000 images, args {'lr': 0.001}\n",
    '{"step": 9499, "loss": 1.0}\n',
    '{"step": 9500, "loss": 1.0}\n',
    '{"step": 9501, "loss": 1.0}\n',
    "# step 9624: signal 15, saved runs/r1/last.pt, stopping\n",
    "# 2026-12-13 19:22:00 resume at step 9624, 22000 images, bf16, args {'lr': 0.001}\n",
    "# step 9550: index now 22000 images\n",
    "# branched from r0 at step 100 (runs/r0/step_000100.pt): something\n",
]


def test_the_log_is_cut_at_the_branch_step():
    kept = branch.log_up_to(LOG, 9500)
    assert kept == [LOG[0], LOG[1], LOG[2], LOG[7]]


def test_a_broken_record_is_dropped_not_fatal():
    assert branch.log_up_to(['{"step": 1, "loss"\n', '{"loss": 1}\n', "# note\n"], 10) == ["# note\n"]


def test_missing_checkpoint_is_named(tmp_path, capsys):
    (tmp_path / "r1").mkdir()
    (tmp_path / "r1" / "step_000500.pt").write_bytes(b"x")
    assert branch.main(["r1", "r2", "1000", "--why", "t", "--runs", str(tmp_path)]) == 1
    err = capsys.readouterr().err
    assert "step_001000.pt does not exist" in err and "step_000500.pt" in err


def test_a_branch_gets_the_checkpoint_anchors_and_cut_log(tmp_path):
    src = tmp_path / "r2"
    src.mkdir()
    (src / "step_009500.pt").write_bytes(b"ckpt")
    (src / "anchors_sizes.json").write_text("{}")
    (src / "log.txt").write_text("".join(LOG[:6]))
    assert branch.main(["r2", "r5", "9500", "--why", "lr 0.003", "--runs", str(tmp_path)]) == 0
    dst = tmp_path / "r5"
    assert (dst / "last.pt").read_bytes() == b"ckpt" and (dst / "anchors_sizes.json").exists()
    log = (dst / "log.txt").read_text().splitlines()
    assert log[:3] == [x.rstrip("\n") for x in LOG[:3]]
    assert log[3].startswith("# branched from r2 at step 9500") and log[3].endswith(": lr 0.003")
    assert branch.main(["r2", "r5", "9500", "--why", "again", "--runs", str(tmp_path)]) == 1  # never overwrites
