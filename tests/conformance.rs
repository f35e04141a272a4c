//! Conformance with the reference numbers of REFERENCE.md on the real SensatUrban frame:
//! depth L1 of SD-tri 2.34 m, Init 576 2.27 m, Init 1024 2.44 m, Init 2025 2.64 m (each
//! within 0.05 m), and the authors' refined mesh 1.42 m at 96.5 % coverage.

mod common;

#[test]
fn eval_frame_matches_reference_numbers() {
    let Some(dir) = common::real_data("terrainmesh-demo", "eval_frame_matches_reference_numbers")
    else {
        return;
    };
    let out = common::terrainmesh(&["eval-frame", dir.to_str().expect("path"), "--json"]);
    let v: serde_json::Value = serde_json::from_str(&out).expect("json");
    for (method, expect) in [
        ("sdtri", 2.34),
        ("init_576", 2.27),
        ("init_1024", 2.44),
        ("init_2025", 2.64),
    ] {
        let m = &v[method];
        let l1 = m["l1_m"].as_f64().expect("l1_m");
        assert!(
            (l1 - expect).abs() <= 0.05,
            "{method}: l1 {l1} vs reference {expect}"
        );
        for key in [
            "rmse_m",
            "abs_rel",
            "sq_rel",
            "chamfer_m2",
            "accuracy_m",
            "completeness_m",
            "precision",
            "recall",
            "fscore",
            "coverage",
        ] {
            let x = m[key].as_f64().unwrap_or(f64::NAN);
            assert!(x.is_finite() && x >= 0.0, "{method}.{key} = {x}");
        }
        // RMSE is never below the mean absolute error.
        assert!(m["rmse_m"].as_f64().unwrap_or(0.0) >= l1);
    }
    let authors = &v["authors_refined"];
    let l1 = authors["l1_m"].as_f64().expect("authors l1");
    let cov = authors["coverage"].as_f64().expect("authors coverage");
    assert!((l1 - 1.42).abs() <= 0.05, "authors' refined mesh l1 {l1}");
    assert!(
        (cov - 0.965).abs() <= 0.005,
        "authors' refined mesh coverage {cov}"
    );
}
