//! The exact rotated IoU against shapely: pairs and shapely's IoU come from
//! tests/fixtures/vision/iou_pairs.json (made by tests/py/gen_iou_pairs.py), random and degenerate
//! (identical, shared edges, zero size, far from the origin); they must agree within 1e-6. The
//! approximate IoU* is checked for its bounds on the same pairs.

use std::path::Path;

use aerograsp::vision::iou::{rotated_iou_approx, rotated_iou_exact};
use aerograsp::vision::Obb;

#[derive(serde::Deserialize)]
struct Pair {
    kind: String,
    a: [f64; 5],
    b: [f64; 5],
    iou: f64,
}

#[derive(serde::Deserialize)]
struct Fixture {
    pairs: Vec<Pair>,
}

fn obb(v: [f64; 5]) -> Obb {
    Obb::new(v[0], v[1], v[2], v[3], v[4])
}

#[test]
fn exact_iou_matches_shapely() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/vision/iou_pairs.json");
    let text = std::fs::read_to_string(&path).unwrap();
    let fx: Fixture = serde_json::from_str(&text).unwrap();
    assert!(fx.pairs.len() > 200);
    let mut worst = (0.0f64, String::new());
    let (mut approx_err, mut random) = (0.0f64, 0usize);
    for (n, p) in fx.pairs.iter().enumerate() {
        let (a, b) = (obb(p.a), obb(p.b));
        for (got, order) in [
            (rotated_iou_exact(&a, &b), "a,b"),
            (rotated_iou_exact(&b, &a), "b,a"),
        ] {
            assert!(got.is_finite() && (0.0..=1.0).contains(&got));
            let err = (got - p.iou).abs();
            if err > worst.0 {
                worst = (
                    err,
                    format!(
                        "pair {n} ({}, {order}): rust {got} shapely {}",
                        p.kind, p.iou
                    ),
                );
            }
            assert!(
                err < 1e-6,
                "pair {n} ({}, {order}): rust {got}, shapely {}",
                p.kind,
                p.iou
            );
        }
        let approx = rotated_iou_approx(&a, &b);
        assert!(
            approx.is_finite() && (0.0..=1.0).contains(&approx),
            "pair {n}: IoU* {approx}"
        );
        if p.kind == "random" {
            approx_err += (approx - p.iou).abs();
            random += 1;
        }
    }
    eprintln!("worst |rust - shapely| = {:.3e} at {}", worst.0, worst.1);
    // Not a pass criterion: how far the paper's IoU* is from the polygon IoU on random pairs.
    eprintln!(
        "mean |IoU* - IoU| over {random} random pairs = {:.3}",
        approx_err / random as f64
    );
}
