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


def _segments(tmp_path, starts, last_step):
    """run_segments of a log holding only the given (date, step, what comes before args, args) start lines."""
    p = tmp_path / "log.txt"
    p.write_text("".join(f"# {date} resume at step {step}, {mid}args {args}\n" for date, step, mid, args in starts))
    return write_card.run_segments(str(p), last_step=last_step)


def test_resumes_with_the_same_arguments_are_one_segment_and_a_decay_starts_a_new_one(tmp_path):
    log = _log(tmp_path, [("start", 0, 0.01, 1), ("resume", 50, 0.01, 1), ("resume", 1900, 0.01, 2),
                          ("resume", 4600, 0.001, 2)])
    segs = write_card.run_segments(log, last_step=5200)
    assert [(s["step"], s["lr"], s["threads"]) for s in segs] == [(0, 0.01, 1), (1900, 0.01, 2), (4600, 0.001, 2)]


def test_restarts_after_the_exported_step_are_left_out(tmp_path):
    log = _log(tmp_path, [("start", 0, 0.01, 1), ("resume", 4600, 0.001, 2)])
    segs = write_card.run_segments(log, last_step=4000)
    assert [(s["step"], s["lr"]) for s in segs] == [(0, 0.01)]


def test_precision_and_hard_negative_weight_start_segments_of_their_own(tmp_path):
    p = tmp_path / "log.txt"
    a = "{'run': 'r2', 'lr': 0.001, 'threads': 1, 'hard_neg': %s}"
    p.write_text("\n".join([
        f"# 2026-12-13 13:57:48 resume at step 9174, 22000 images, args {a % 0.0}".replace(", 'hard_neg': 0.0", ""),
        f"# 2026-12-13 14:57:48 resume at step 9221, 22000 images, bf16, args {a % 0.0}",
        f"# 2026-12-13 15:57:48 resume at step 9500, 22000 images, bf16, args {a % 10.0}",
        f"# 2026-12-13 16:57:48 resume at step 9608, 22000 images, bf16, args {a % 10.0}",
    ]) + "\n")
    segs = write_card.run_segments(str(p), last_step=12000)
    assert [(s["step"], s["precision"], s["hard_neg"]) for s in segs] == [(9174, "fp32", 0.0), (9221, "bf16", 0.0),
                                                                        (9500, "bf16", 10.0)]
    assert write_card._spans(segs, 12000, "precision") == [["fp32", 9174, 9221], ["bf16", 9221, 12000]]


def test_a_gradient_clip_change_starts_a_segment_and_old_logs_read_as_clip_1(tmp_path):
    p = tmp_path / "log.txt"
    a = "{'run': 'r5', 'lr': 0.003, 'threads': 1, 'hard_neg': 10.0%s}"
    p.write_text("\n".join([
        f"# 2026-12-13 21:00:00 resume at step 22501, 20000 images, bf16, args {a % ''}",
        "# 2026-12-13 23:10:00 resume at step 28000, 20000 images, bf16, args " + a % ", 'clip_norm': 10.0",
    ]) + "\n")
    segs = write_card.run_segments(str(p), last_step=30000)
    assert [(s["step"], s["clip"]) for s in segs] == [(22501, 1.0), (28000, 10.0)]
    assert write_card._spans(segs, 30000, "clip") == [[1.0, 22501, 28000], [10.0, 28000, 30000]]


def test_failure_table_lists_recall_by_attribute():
    t = write_card.failure_table({"recall_by": {"long_side_px": {"0-40": [204, 338]}, "look": {"glass": [1, 2]}},
                                  "fp_per_image_at": 0.5, "fp_per_image": 5.83, "images_with_fp": 486})
    assert "| box long side (px) | 0-40: 204/338 |" in t and "| look | glass: 1/2 |" in t
    assert "5.83 an image" in t
    t = write_card.failure_table({"recall_by": {}, "fp_per_image_at": 0.5, "fp_per_image": 0.0, "images_with_fp": 0},
                                 theta_size={"0-40": {"median": 6.4, "p95": 34.7, "n": 147}})
    assert "long side in px (median / p95 deg, n): 0-40: 6.4 / 34.7 (147)" in t
    t = write_card.failure_table({"recall_by": {}, "fp_per_image_at": 0.5, "fp_per_image": 0.0, "images_with_fp": 0},
                                 theta_score={"0-0.5": {"median": 7.1, "p95": 30.2, "n": 80},
                                              "0.5+": {"median": 2.9, "p95": 14.0, "n": 350}})
    assert "by the detection's score (median / p95 deg, n): 0-0.5: 7.1 / 30.2 (80); 0.5+: 2.9 / 14.0 (350)" in t
    t = write_card.failure_table({"recall_by": {}, "fp_per_image_at": 0.5, "fp_per_image": 1.4, "images_with_fp": 9,
                                  "fp_kinds": {"background": 5, "duplicate": 3, "off_target": 1}})
    assert "5 on background" in t and "3 duplicates" in t and "1 on a missed bottle" in t


def test_a_grown_fine_head_and_a_conf_target_are_read_from_the_segments(tmp_path):
    segs = _segments(tmp_path, [("2026-12-13 10:00:00", 0, "100 images, bf16, ", {"lr": 0.01, "head": None}),
                                ("2026-12-14 01:00:00", 27500, "22000 images, bf16, ", {"lr": 0.003, "head": "fine"}),
                                ("2026-12-14 02:00:00", 29000, "22000 images, bf16, ",
                                 {"lr": 0.003, "head": None, "conf_target": "one"})], 30000)
    assert [(s["step"], s["head"], s["conf_target"]) for s in segs] == [(0, None, "iou"), (27500, "fine", "iou"),
                                                                      (29000, None, "one")]
    assert write_card.grown_segment(segs)["step"] == 27500
    assert "grown at step 27500" in write_card.head_extra("fine", write_card.grown_segment(segs))
    assert "learning rate 10x the base" in write_card.head_extra("fine", write_card.grown_segment(segs))
    assert write_card.head_extra("linear", None) == ""
    assert "top-down" in write_card.head_extra("p8td", None) and "preds_fine" in write_card.head_extra("p8", None)
    assert write_card.conf_target_note(segs, 30000) == (" Positives' confidence target by segment: iou for steps "
                                                        "0-29000; one for steps 29000-30000 (one = 1 instead of the IoU).")
    assert write_card.grown_segment(segs[:1]) is None and write_card.conf_target_note(segs[:1], 100) == ""


def test_hidden_bottles_get_a_label_line_and_the_old_figure_a_row():
    ev = dict(difficult_boxes=6, visible_min=0.5, ap50_incl_hidden=0.539)
    line, row = write_card.hidden_line(ev, 533)
    assert "6 of 533 test boxes" in line and "less than 0.5" in line and "difficult" in line
    assert row.startswith("| AP@0.5 counting the 6 hidden bottles as misses") and "| 0.539 |" in row
    assert write_card.hidden_line({}, 533) == ("", "")


def test_min_pos_and_the_hidden_bottle_ignore_are_read_from_the_segments(tmp_path):
    segs = _segments(tmp_path, [("2026-12-13 10:00:00", 0, "100 images, bf16, ", {"lr": 0.01}),
                                ("2026-12-14 04:25:01", 27500, "22000 images, bf16, ", {"lr": 0.003, "min_pos": 1}),
                                ("2026-12-14 05:00:00", 29000, "22000 images, 359 hidden boxes ignored, bf16, ",
                                 {"lr": 0.003, "min_pos": 3})], 30000)
    assert [(s["step"], s["min_pos"], s["hidden_ignored"]) for s in segs] == [(0, 1, False), (27500, 1, True),
                                                                            (29000, 3, True)]
    note = write_card.match_note(segs, 30000)
    assert "N by segment: 1 for steps 0-29000; 3 for steps 29000-30000." in note
    assert "no positive and no negative anchors for steps 27500-30000;" in note
    assert write_card.match_note(segs[:1], 100) == ""


def test_factorized_output_convs_get_a_sentence_with_the_step_they_started(tmp_path):
    p = tmp_path / "log.txt"
    p.write_text("# step 35500: factorized {'head': 96, 'p8_out': 48} from 200 training images, output variance dropped "
                 "{'head': 0.0087, 'p8_out': 0.0041}\n")
    note = write_card.low_rank_note({"head": 96, "p8_out": 48}, str(p))
    assert "`head` to rank 96, `p8_out` to rank 48" in note and "at step 35500" in note
    assert write_card.low_rank_note(None, str(p)) == "" and write_card.low_rank_note({}, str(p)) == ""
    assert "at step" not in write_card.low_rank_note({"head": 96}, str(tmp_path / "missing.txt"))


def test_a_recovered_run_says_whose_steps_came_before_and_where_their_schedule_is(tmp_path):
    p = tmp_path / "log.txt"
    p.write_text("# 2026-12-14 11:30:00 recovered at step 33000 from models/rotation_squeezedet.onnx of commit c96432a "
                 "(run r18): BN unfolded, statistics from 200 training images, momentum zero; steps 0-33000 are r18's\n"
                 f"# 2026-12-14 11:31:00 resume at step 33000, 22000 images, bf16, args {ARGS % (0.002, 2)}\n")
    line = write_card.recovered_line(str(p))
    assert line.startswith("- Steps 0-33000 are run r18's.") and line.endswith("\n")
    assert "`git show c96432a:models/MODEL_CARD.md`" in line and "start at step 33000" in line
    # the recovery line is no segment of its own: the first one is the resume after it
    assert [sg["step"] for sg in write_card.run_segments(str(p), 34000)] == [33000]
    no_commit = tmp_path / "other.txt"
    no_commit.write_text("# 2026-12-14 11:30:00 recovered at step 500 from x.onnx (run r1): momentum zero\n")
    assert "that model's card" in write_card.recovered_line(str(no_commit))
    assert write_card.recovered_line(str(tmp_path / "missing.txt")) == ""
    plain = tmp_path / "plain.txt"
    plain.write_text(f"# 2026-12-13 13:57:48 start at step 0, 2000 images, args {ARGS % (0.01, 1)}\n")
    assert write_card.recovered_line(str(plain)) == ""


def test_calibration_note_reads_calibrate_py_output(tmp_path):
    import json

    p = tmp_path / "calibration.json"
    p.write_text(json.dumps({"block": {"candidate_min_score": 0.05, "features": ["logit", "log_voters"], "weights": [1, 2],
                                       "bias": 0, "fitted_on": "training/data/val, 500 images"},
                             "held_out": [{"raw": 0.634, "calibrated": 0.675}, {"raw": 0.616, "calibrated": 0.656}]}))
    note = write_card.calibration_note(str(p))
    assert "logit, log_voters" in note and "training/data/val, 500 images" in note
    assert "0.634 -> 0.675, 0.616 -> 0.656" in note
    assert write_card.calibration_note(None) == ""
    approx = write_card.approx_calibration_note(str(p))
    assert "score_calibration_approx" in approx and "0.634 -> 0.675, 0.616 -> 0.656" in approx
    assert write_card.approx_calibration_note(None) == ""


def test_the_calibration_limit_is_a_list_item():
    assert write_card.CALIBRATION_LIMIT.startswith("- ") and write_card.CALIBRATION_LIMIT.endswith(".\n")


def test_the_index_history_comes_from_start_resume_and_refresh_lines(tmp_path):
    p = tmp_path / "log.txt"
    p.write_text("# 2026-12-14 11:25:12 resume at step 33000, 21500 images, 359 hidden boxes ignored, args {}\n"
                 "# step 33000: index now 21750 images\n"
                 '{"step": 33001, "loss": 1.0}\n'
                 "# step 33050: index now 22000 images\n"
                 "# 2026-12-14 13:45:39 resume at step 37505, 22000 images, args {}\n"
                 "# step 45100: index now 22750 images\n"
                 "# step 45150: index now 23500 images\n")
    ev = write_card.index_events(str(p), last_step=45120)
    assert ev == [(33000, 21500), (33000, 21750), (33050, 22000), (45100, 22750)]
    assert write_card.first_step_beyond(ev, 20000) == 33000
    assert write_card.first_step_beyond(ev, 30000) is None
    line = write_card.growth_line(write_card.index_events(str(p), last_step=50000), 22000)
    assert "22000 images before step 45100, 23500 from step 45150" in line
    assert write_card.growth_line(ev, 30000) == ""


def test_an_averaged_checkpoint_says_what_it_averaged():
    note = write_card.averaged_note(dict(averaged_from=[40500, 41000, 41500], bn="reestimated on 50 training batches"))
    assert "3 checkpoints at steps 40500-41500 (every 500; `training/average.py`" in note and "reestimated on 50 training batches" in note
    assert write_card.averaged_note(dict(step=5)) == ""


def test_bootstrap_intervals_go_beside_the_figures_and_old_evaluations_get_none():
    boot = {"resamples": 1000, "level": 0.95, "ap50_all_point": {"lo": 0.651, "hi": 0.7123, "se": 0.016},
            "theta_err_deg_median": {"lo": 2.3, "hi": 2.8, "se": 0.1}, "theta_err_deg_p95": {"lo": 15.9, "hi": 21.0, "se": 1.3}}
    assert write_card.intervals(boot, "ap50_all_point") == " (95 % interval 0.651-0.712 over 1000 resamples of the test images)"
    assert write_card.intervals(boot, "theta_err_deg_median", "theta_err_deg_p95", digits=1) == (
        " (95 % interval 2.3-2.8 / 15.9-21.0 over 1000 resamples of the test images)")
    assert write_card.intervals(None, "ap50_all_point") == ""
    assert write_card.intervals({"resamples": 0}, "ap50_all_point") == ""
    assert write_card.intervals(dict(boot, theta_err_deg_p95=None), "theta_err_deg_median", "theta_err_deg_p95") == ""
