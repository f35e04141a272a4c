//! End to end on the built-in procedural scene (no external data): render a flight with
//! the CLI, read it back with the one loader, and evaluate it.

mod common;

use terrainmesh_dataset::io::sparse_points;
use terrainmesh_dataset::layout::Sequence;

#[test]
fn render_then_evaluate_a_procedural_flight() {
    let dir = common::temp_dir("procedural-flight");
    let seq_dir = dir.join("seq");
    let seq = seq_dir.to_str().expect("path");
    common::terrainmesh(&[
        "dataset",
        "render",
        "--scene",
        "procedural",
        "--scene-size-m",
        "260",
        "--seed",
        "11",
        "--out",
        seq,
        "--frames",
        "6",
        "--points",
        "500,1000",
    ]);
    let s = Sequence::open(&seq_dir, None).expect("open");
    assert_eq!(s.frames.len(), 6);
    assert_eq!(s.sparse_counts, vec![500, 1000]);
    for i in 0..s.frames.len() {
        let depth = s.depth(i).expect("depth");
        let labels = s.semantics(i).expect("labels").expect("present");
        assert_eq!((depth.width, labels.width), (512, 512));
        assert!(depth.valid_fraction() > 0.9);
        // Noiseless keypoints carry exactly the ground-truth depth (to the cm encoding),
        // and the 500-point set is a subset of the 1000-point set.
        let p500 = sparse_points(&s.sparse(i, 500).expect("pcds"));
        let p1000 = sparse_points(&s.sparse(i, 1000).expect("pcds"));
        assert_eq!((p500.len(), p1000.len()), (500, 1000));
        for p in &p500 {
            let gt = depth.depth_m(p.v as u32, p.u as u32).expect("valid gt") as f64;
            assert!((gt - p.depth_m).abs() < 1e-6);
            assert!(p1000.contains(p));
        }
    }
    let json_path = dir.join("eval.json");
    let figures = dir.join("figures");
    common::terrainmesh(&[
        "eval",
        "--dataset",
        seq,
        "--methods",
        "sdtri,init",
        "--points",
        "1000",
        "--json",
        json_path.to_str().expect("path"),
        "--figures",
        figures.to_str().expect("path"),
        "--figure-frames",
        "2",
        "--ceiling",
    ]);
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json_path).expect("json")).expect("parse");
    assert_eq!(v["frames"], 6);
    for m in ["sdtri", "init_1024"] {
        let l1 = v[m]["l1_m"].as_f64().expect("l1");
        // Noiseless points at ~100 m over buildings and trees: metre-level, not tens.
        assert!(l1 > 0.0 && l1 < 5.0, "{m} l1 {l1}");
        assert!(v[m]["fscore"].as_f64().expect("f") > 0.0);
    }
    // Init's grid covers the whole image; SD-tri only the points' convex hull.
    assert!(v["init_1024"]["coverage"].as_f64().unwrap_or(0.0) > 0.99);
    assert!(
        v["sdtri"]["coverage"].as_f64().unwrap_or(1.0)
            <= v["init_1024"]["coverage"].as_f64().unwrap_or(0.0)
    );
    // The grid fitted to the truth itself beats both fits to 1000 points.
    let ceiling = v["grid_ceiling_1024"]["l1_m"].as_f64().expect("ceiling l1");
    for m in ["sdtri", "init_1024"] {
        let l1 = v[m]["l1_m"].as_f64().expect("l1");
        assert!(
            ceiling > 0.0 && ceiling < l1,
            "grid ceiling {ceiling} against {m} {l1}"
        );
    }
    assert!(figures.join("fig8_1000pts.png").is_file());
    let _ = std::fs::remove_dir_all(&dir);
}
