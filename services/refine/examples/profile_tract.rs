//! Per-operator profile of a refinement model on tract (issue 14, `PROFILE.md`): tract's
//! optimized plan of the ONNX file, as ort-tract builds it with
//! `GraphOptimizationLevel::All`, run on one thread with a timer around every node.
//!
//! ```text
//! cargo run --release -p terrainmesh-refine --example profile_tract -- [MODEL.onnx] [RUNS]
//! ```
//!
//! Prints the median and best wall time of a plain run, then the sum over nodes by
//! operator, by part of the network (stem, rest of the backbone, vertex head) and the
//! slowest nodes of the head. Inputs: a zero image, the grid at unit depth spanning 80 %
//! of the view, camera [0.8, 0.8, 0.5, 0.5]: every dense operator costs the same whatever
//! the values, and the vertices sample inside the maps as real keyframes do. Timings on a
//! shared machine vary between runs; compare two models in alternation.
use anyhow::{Context, Result, anyhow};
use std::collections::BTreeMap;
use std::time::Instant;
use tract_onnx::prelude::*;
use tract_onnx::tract_core::model::typed::{TypedSimplePlan, TypedSimpleState};

fn inputs(plan: &TypedSimplePlan) -> Result<TVec<TValue>> {
    let model = plan.model();
    let mut out = TVec::new();
    for outlet in model.input_outlets()? {
        let fact = model.outlet_fact(*outlet)?;
        let shape: Vec<usize> = fact
            .shape
            .as_concrete()
            .ok_or_else(|| anyhow!("input {outlet:?} has no fixed shape"))?
            .to_vec();
        let mut data = vec![0f32; shape.iter().product()];
        if shape.len() == 3 && shape[2] == 3 {
            let n = (shape[1] as f64).sqrt().round() as usize;
            for (i, v) in data.chunks_mut(3).enumerate() {
                v[0] = ((i % n) as f32 / (n - 1) as f32 - 0.5) * 0.8;
                v[1] = ((i / n) as f32 / (n - 1) as f32 - 0.5) * 0.8;
                v[2] = 1.0;
            }
        } else if shape.len() == 2 && shape[1] == 4 {
            data.copy_from_slice(&[0.8, 0.8, 0.5, 0.5]);
        }
        out.push(Tensor::from_shape::<f32>(&shape, &data)?.into());
    }
    Ok(out)
}

/// The part of the network a node belongs to, from the scope names PyTorch's exporter
/// gives (`.../stem...`, `.../layers.N...`, the rest is the vertex head).
fn part(node_name: &str) -> &'static str {
    if node_name.contains("stem") {
        "stem (7x7/2 conv, max-pool)"
    } else if node_name.contains("/layers.") {
        "backbone layers 1-4"
    } else {
        "vertex head (sampling, bottleneck, graph convs)"
    }
}

fn main() -> Result<()> {
    let mut args = std::env::args().skip(1);
    let path = args
        .next()
        .unwrap_or_else(|| "services/refine/model/terrainmesh-refine.onnx".into());
    let runs: usize = match args.next() {
        Some(s) => s.parse::<usize>().context("RUNS must be a number")?.max(1),
        None => 20,
    };
    let model = tract_onnx::onnx()
        .model_for_path(&path)
        .with_context(|| format!("reading {path}"))?
        .into_optimized()?;
    println!(
        "{path}: {} nodes in tract's optimized plan",
        model.nodes().len()
    );
    let plan = TypedSimplePlan::new(model)?;
    let inputs = inputs(&plan)?;
    let mut state = TypedSimpleState::new(&plan)?;
    for _ in 0..3 {
        state.run(inputs.clone())?;
    }
    let mut wall: Vec<f64> = Vec::with_capacity(runs);
    for _ in 0..runs {
        let t = Instant::now();
        state.run(inputs.clone())?;
        wall.push(t.elapsed().as_secs_f64() * 1e3);
    }
    wall.sort_unstable_by(f64::total_cmp);
    println!(
        "plain run: median {:.2} ms, best {:.2} ms ({} runs)",
        wall[wall.len() / 2],
        wall[0],
        wall.len()
    );
    let mut per_node: BTreeMap<usize, (String, String, f64)> = BTreeMap::new();
    for _ in 0..runs {
        state.run_plan_with_eval(inputs.clone(), |ctx, op_state, node, input| {
            let t = Instant::now();
            let r = tract_onnx::tract_core::plan::eval(ctx, op_state, node, input);
            let ms = t.elapsed().as_secs_f64() * 1e3 / runs as f64;
            per_node
                .entry(node.id)
                .or_insert_with(|| (node.op().name().to_string(), node.name.clone(), 0.0))
                .2 += ms;
            r
        })?;
    }
    let total: f64 = per_node.values().map(|n| n.2).sum();
    println!("sum over nodes (with the timers): {total:.2} ms\n");
    let mut by_op: BTreeMap<&str, (f64, usize)> = BTreeMap::new();
    let mut by_part: BTreeMap<&str, (f64, usize)> = BTreeMap::new();
    for (op, name, ms) in per_node.values() {
        let e = by_op.entry(op.as_str()).or_default();
        e.0 += ms;
        e.1 += 1;
        let e = by_part.entry(part(name)).or_default();
        e.0 += ms;
        e.1 += 1;
    }
    for (title, table) in [("part", by_part), ("operator", by_op)] {
        let mut rows: Vec<_> = table.into_iter().collect();
        rows.sort_by(|a, b| b.1.0.total_cmp(&a.1.0));
        println!("| {title} | ms | share | nodes |\n|---|---|---|---|");
        for (k, (ms, n)) in rows.iter().take(20) {
            println!("| {k} | {ms:.2} | {:.0} % | {n} |", 100.0 * ms / total);
        }
        println!();
    }
    let mut head: Vec<_> = per_node
        .values()
        .filter(|n| part(&n.1).starts_with("vertex"))
        .collect();
    head.sort_by(|a, b| b.2.total_cmp(&a.2));
    println!("slowest nodes of the vertex head:");
    for (op, name, ms) in head.iter().take(15) {
        println!("  {ms:6.3} ms  {op}  {name}");
    }
    Ok(())
}
