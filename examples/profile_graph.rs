//! Per-node profile of one bundle graph under tract, loaded and optimised exactly as the runtime
//! does (`src/runtime/net.rs`, `load_plan`): `model_for_path`, `with_input_fact` per input,
//! `into_optimized`, `into_runnable`.
//!
//! ```sh
//! cargo build --release --example profile_graph
//! target/release/examples/profile_graph --model out/small_random --graph decoder --runs 20
//! ```
//!
//! Inputs are realistic: the encoder gets two noise images, the decoder the encoder's tokens
//! for them and the pointmap graph the tokens and the decoder's hook maps. The graph then runs
//! `--warmup` + `--runs` times in one reused run state; each measured run goes through
//! `SimpleState::run_plan_with_eval` with a closure that times `tract_core::plan::eval` for
//! every node. Printed: the median/min plain run time (`state.run`, no per-node hook), the
//! median profiled total, the share per op kind (`node.op().name()`) and the costliest nodes
//! (median per run), with the op's `info()` and output shapes. `--dump` lists the optimised
//! graph (every node with its op, inputs and output facts).

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use clap::Parser;
use pointst3r::runtime::Bundle;
use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::OpState;
use tract_onnx::tract_core::plan::{eval, EvalContext};

#[derive(Parser)]
#[command(about = "Per-node tract profile of one bundle graph")]
struct Args {
    /// Model bundle folder.
    #[arg(long)]
    model: PathBuf,
    /// Graph: encoder, decoder or pointmap.
    #[arg(long, default_value = "decoder")]
    graph: String,
    /// Measured runs (medians are reported).
    #[arg(long, default_value_t = 10)]
    runs: usize,
    /// Unmeasured runs first.
    #[arg(long, default_value_t = 2)]
    warmup: usize,
    /// Nodes listed.
    #[arg(long, default_value_t = 30)]
    top: usize,
    /// Print the optimised graph's nodes.
    #[arg(long)]
    dump: bool,
}

type Plan = Arc<TypedSimplePlan>;

/// As `src/runtime/net.rs` `load_plan`.
fn load_plan(path: &Path, inputs: &[Vec<usize>]) -> Result<Plan> {
    let mut model = tract_onnx::onnx()
        .model_for_path(path)
        .with_context(|| format!("loading {}", path.display()))?;
    for (i, shape) in inputs.iter().enumerate() {
        model = model.with_input_fact(i, f32::fact(shape.clone()).into())?;
    }
    Ok(model.into_optimized()?.into_runnable()?)
}

fn noise(shape: &[usize], seed: u32) -> TValue {
    let n: usize = shape.iter().product();
    let mut s = seed.wrapping_mul(2_654_435_761).wrapping_add(1);
    let v: Vec<f32> = (0..n)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 17;
            s ^= s << 5;
            (s >> 8) as f32 / (1u32 << 23) as f32 - 1.0
        })
        .collect();
    Tensor::from_shape(shape, &v).expect("shape").into()
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

fn shapes(model: &TypedModel, node: &TypedNode) -> String {
    let _ = model;
    node.outputs
        .iter()
        .map(|o| format!("{:?}", o.fact.shape.as_concrete().unwrap_or(&[])))
        .collect::<Vec<_>>()
        .join(",")
}

fn main() -> Result<()> {
    let a = Args::parse();
    if a.runs == 0 {
        bail!("--runs must be at least 1");
    }
    let bundle = Bundle::open_with(&a.model, false)?;
    let m = bundle.manifest();
    let spec = |name: &str| {
        m.graphs
            .get(name)
            .with_context(|| format!("no `{name}` graph in the bundle"))
    };
    let shapes_of = |name: &str| -> Result<Vec<Vec<usize>>> {
        Ok(spec(name)?.inputs.iter().map(|t| t.shape.clone()).collect())
    };
    let path_of = |name: &str| -> Result<PathBuf> { Ok(bundle.dir().join(&spec(name)?.file)) };

    // Realistic inputs: noise images -> encoder -> decoder -> pointmap.
    let t0 = Instant::now();
    let enc_in = shapes_of("encoder")?;
    let inputs: TVec<TValue> = if a.graph == "encoder" {
        tvec!(noise(&enc_in[0], 1))
    } else {
        let enc = load_plan(&path_of("encoder")?, &enc_in)?;
        let mut st = enc.spawn()?;
        let t1 = st.run(tvec!(noise(&enc_in[0], 1)))?.remove(0);
        let t2 = st.run(tvec!(noise(&enc_in[0], 2)))?.remove(0);
        if a.graph == "decoder" {
            tvec!(t1, t2)
        } else {
            let dec = load_plan(&path_of("decoder")?, &shapes_of("decoder")?)?;
            let outs = dec.spawn()?.run(tvec!(t1.clone(), t2.clone()))?;
            let names = &spec("decoder")?.outputs;
            let pos = |n: &str| names.iter().position(|t| t.name == n).context(n.to_string());
            tvec!(
                t1,
                t2,
                outs[pos("hooks1")?].clone(),
                outs[pos("hooks2")?].clone()
            )
        }
    };
    let path = path_of(&a.graph)?;
    let t_load = Instant::now();
    let plan = load_plan(&path, &shapes_of(&a.graph)?)?;
    eprintln!(
        "{}: loaded + optimised in {:.0} ms (inputs prepared in {:.0} ms)",
        path.display(),
        ms(t_load.elapsed()),
        ms(t_load - t0)
    );
    let model = plan.model();
    if a.dump {
        for id in plan.order_without_consts() {
            let n = model.node(*id);
            let ins: Vec<String> = n.inputs.iter().map(|o| format!("{}", o.node)).collect();
            println!(
                "#{:<5} {:<22} {:<40} <- [{}] -> {}  {}",
                id,
                n.op().name(),
                n.name,
                ins.join(","),
                shapes(model, n),
                n.op().info()?.join("; ")
            );
        }
    }

    let mut state = plan.spawn()?;
    for _ in 0..a.warmup {
        state.run(inputs.clone())?;
    }
    // Plain runs (no per-node hook), interleaved with the profiled ones below so that both see
    // the same machine load.
    let mut plain = Vec::with_capacity(a.runs);
    let mut profiled = Vec::with_capacity(a.runs);
    let nodes = model.nodes().len();
    let mut per_node: Vec<Vec<f64>> = vec![Vec::with_capacity(a.runs); nodes];
    for _ in 0..a.runs {
        let t = Instant::now();
        state.run(inputs.clone())?;
        plain.push(ms(t.elapsed()));

        let mut times = vec![0f64; nodes];
        let t = Instant::now();
        state.run_plan_with_eval(
            inputs.clone(),
            |ctx: &EvalContext, st: Option<&mut (dyn OpState + 'static)>, node: &TypedNode, ins| {
                let t = Instant::now();
                let r = eval(ctx, st, node, ins);
                times[node.id] += ms(t.elapsed());
                r
            },
        )?;
        profiled.push(ms(t.elapsed()));
        for (acc, t) in per_node.iter_mut().zip(times) {
            acc.push(t);
        }
    }
    let min_plain = plain.iter().cloned().fold(f64::INFINITY, f64::min);
    let plain_med = median(&mut plain);
    let prof_med = median(&mut profiled);
    let node_med: Vec<f64> = per_node.iter_mut().map(|v| median(v)).collect();
    let sum: f64 = node_med.iter().sum();
    println!(
        "{} ({} nodes in plan): plain run median {:.2} ms (min {:.2}), profiled run median {:.2} ms, sum of node medians {:.2} ms, {} runs",
        a.graph,
        plan.order_without_consts().len(),
        plain_med,
        min_plain,
        prof_med,
        sum,
        a.runs
    );

    let mut by_op: HashMap<String, (f64, usize)> = HashMap::new();
    for (id, t) in node_med.iter().enumerate() {
        if *t > 0.0 {
            let e = by_op
                .entry(model.node(id).op().name().to_string())
                .or_default();
            e.0 += t;
            e.1 += 1;
        }
    }
    let mut by_op: Vec<_> = by_op.into_iter().collect();
    by_op.sort_by(|a, b| b.1 .0.total_cmp(&a.1 .0));
    println!("\nper op kind (median ms per run, share of node sum, nodes):");
    for (name, (t, n)) in &by_op {
        println!(
            "  {:<28} {:>8.3} ms {:>5.1}%  x{}",
            name,
            t,
            100.0 * t / sum,
            n
        );
    }

    let mut ids: Vec<usize> = (0..nodes).filter(|i| node_med[*i] > 0.0).collect();
    ids.sort_by(|a, b| node_med[*b].total_cmp(&node_med[*a]));
    println!("\ntop {} nodes (median ms per run):", a.top.min(ids.len()));
    for id in ids.iter().take(a.top) {
        let n = model.node(*id);
        println!(
            "  {:>7.3} ms {:>5.1}%  #{:<5} {:<20} {:<44} -> {}  {}",
            node_med[*id],
            100.0 * node_med[*id] / sum,
            id,
            n.op().name(),
            n.name,
            shapes(model, n),
            n.op().info()?.join("; ")
        );
    }
    Ok(())
}
