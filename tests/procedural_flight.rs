//! End to end on the built-in procedural scene (no external data): render a flight with
//! the CLI, read it back with the one loader, and evaluate it.

mod common;

use terrainmesh_dataset::io::sparse_points;
use terrainmesh_dataset::layout::Sequence;

/// `terrainmesh dataset render` of a 260 m procedural scene into `out`, with `extra`
/// arguments.
fn render_procedural(out: &str, extra: &[&str]) {
    let mut args = vec![
        "dataset",
        "render",
        "--scene",
        "procedural",
        "--scene-size-m",
        "260",
        "--out",
        out,
    ];
    args.extend_from_slice(extra);
    common::terrainmesh(&args);
}

/// `terrainmesh eval` of the sequence at `seq` with `extra` arguments, its JSON written to
/// `json` and read back, figures into `figures`.
fn evaluate(
    seq: &str,
    json: &std::path::Path,
    figures: &std::path::Path,
    extra: &[&str],
) -> serde_json::Value {
    let mut args = vec![
        "eval",
        "--dataset",
        seq,
        "--json",
        json.to_str().expect("path"),
        "--figures",
        figures.to_str().expect("path"),
    ];
    args.extend_from_slice(extra);
    common::terrainmesh(&args);
    serde_json::from_str(&std::fs::read_to_string(json).expect("json")).expect("parse")
}

#[test]
fn render_then_evaluate_a_procedural_flight() {
    let dir = common::temp_dir("procedural-flight");
    let seq_dir = dir.join("seq");
    let seq = seq_dir.to_str().expect("path");
    render_procedural(
        seq,
        &["--seed", "11", "--frames", "6", "--points", "500,1000"],
    );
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
    let figures = dir.join("figures");
    let v = evaluate(
        seq,
        &dir.join("eval.json"),
        &figures,
        &[
            "--methods",
            "sdtri,init",
            "--points",
            "1000",
            "--figure-frames",
            "2",
            "--ceiling",
        ],
    );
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

/// `eval --merge` measures holes and fins from above: the footprint is the union of the
/// local meshes, so stacking (that union) has no hole, and for every map the footprint
/// splits exactly into what it covers, its interior holes and what it leaves at its
/// edges.
#[test]
fn merge_evaluation_reports_holes_and_fins_from_above() {
    let dir = common::temp_dir("procedural-merge");
    let seq_dir = dir.join("seq");
    let seq = seq_dir.to_str().expect("path");
    render_procedural(
        seq,
        &[
            "--seed", "12", "--frames", "8", "--noise", "slam", "--points", "1000",
        ],
    );
    let figures = dir.join("figures");
    let v = evaluate(
        seq,
        &dir.join("merge.json"),
        &figures,
        &[
            "--merge",
            "--every",
            "1",
            "--methods",
            "init",
            "--figure-frames",
            "1",
        ],
    );
    assert_eq!(v["fill_holes"], true);
    let footprint = v["footprint_area_m2"].as_f64().expect("footprint");
    assert!(footprint > 1000.0, "{footprint}");
    let cell_m2 = v["topdown_cell_m"].as_f64().expect("cell").powi(2);
    for key in ["stacking", "merge", "merge_no_fuse"] {
        let h = &v[key]["holes"];
        let area = |k: &str| h[k].as_f64().unwrap_or(f64::NAN);
        let parts = area("covered_footprint_area_m2")
            + area("interior_hole_area_m2")
            + area("uncovered_edge_area_m2");
        assert!(
            (parts - footprint).abs() <= 0.5 * cell_m2,
            "{key}: {parts} against {footprint}"
        );
        let f = &v[key]["fins"];
        let frac = f["fin_area_frac"].as_f64().expect("fins");
        assert!((0.0..=1.0).contains(&frac), "{key}: {frac}");
        assert!(f["true_z_min_m"].as_f64() < f["true_z_max_m"].as_f64());
    }
    assert_eq!(v["stacking"]["holes"]["interior_holes"], 0);
    assert_eq!(v["stacking"]["holes"]["uncovered_edge_area_m2"], 0.0);
    assert!(v["merge"]["vertices"].as_u64() < v["stacking"]["vertices"].as_u64());
    assert!(figures.join("holes.png").is_file());
    // The paper's merge alone (`--no-fill`) leaves holes that the fill, the close and the
    // zip take away (measured: 1052 m^2 in 53 holes against 8 m^2 in 3), and both maps
    // stay valid oriented manifolds.
    let paper = evaluate(
        seq,
        &dir.join("paper.json"),
        &dir.join("paper-figures"),
        &["--merge", "--every", "1", "--methods", "init", "--no-fill"],
    );
    assert_eq!(paper["fill_holes"], false);
    let hole_m2 = |v: &serde_json::Value| {
        v["merge"]["holes"]["interior_hole_area_m2"]
            .as_f64()
            .expect("hole area")
    };
    assert!(
        hole_m2(&v) <= 0.1 * hole_m2(&paper) && hole_m2(&paper) > 100.0,
        "holes with the fill {} m^2, without {} m^2",
        hole_m2(&v),
        hole_m2(&paper)
    );
    for map in [&v, &paper] {
        assert_eq!(
            map["merge"]["topology_valid"], true,
            "{}",
            map["merge"]["topology"]
        );
    }
    // Best effort: a temporary folder left behind changes no result.
    let _ = std::fs::remove_dir_all(&dir);
}
