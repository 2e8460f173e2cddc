//! Per-node profile of one bundle graph under tract, loaded and optimised exactly as the runtime
//! does (`src/runtime/net.rs`, `load_plan`): `model_for_path`, `with_input_fact` per input,
//! `into_optimized`, `into_runnable`.
//!
//! ```sh
//! cargo build --release --example profile_graph
//! target/release/examples/profile_graph --model out/small_random --graph decoder --runs 20
//! target/release/examples/profile_graph --model out/small_random --graph encoder --time-only
//! target/release/examples/profile_graph --onnx some.onnx --input-shape 1,192,288 --runs 50
//! ```
//!
//! Inputs are realistic: the encoder gets two noise images, the decoder the encoder's tokens
//! for them and the pointmap graph the tokens and the decoder's hook maps. The graph then runs
//! `--warmup` + `--runs` times in one reused run state; each measured run goes through
//! `SimpleState::run_plan_with_eval` with a closure that times `tract_core::plan::eval` for
//! every node. Printed: the median/min plain run time (`state.run`, no per-node hook), the
//! median profiled total, the share per op kind (`node.op().name()`) and the costliest nodes
//! (median per run), with the op's `info()` and output shapes. `--dump` lists the optimised
//! graph (every node with its op, inputs and output facts); `--time-only` skips the profile
//! and prints the plain runs' median and minimum as one JSON line. Times are this thread's CPU
//! time by default (`--clock cpu`, Linux): on a machine shared with other jobs it counts only
//! the time the graph actually ran; `--clock wall` for elapsed time. `--onnx` profiles a bare
//! ONNX file on noise inputs instead of a bundle graph. Like the runtime, this sets tract's
//! `TRACT_KEPT_PACK_BYTES` to 0 unless the environment sets it.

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
    #[arg(long, required_unless_present = "onnx")]
    model: Option<PathBuf>,
    /// A bare ONNX file instead of a bundle graph (noise inputs shaped by `--input-shape`).
    #[arg(long)]
    onnx: Option<PathBuf>,
    /// Input shapes for `--onnx`, e.g. `1,192,256` (once per input).
    #[arg(long = "input-shape")]
    input_shape: Vec<String>,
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
    /// Only time plain runs (no per-node profile); prints one JSON line.
    #[arg(long)]
    time_only: bool,
    /// Clock: `cpu` (this thread's CPU time, which a busy machine's other jobs disturb far
    /// less) or `wall`.
    #[arg(long, default_value = "cpu")]
    clock: String,
}

/// A point in time on the chosen clock.
#[derive(Clone, Copy)]
enum Stamp {
    Wall(Instant),
    Cpu(Duration),
}

#[cfg(target_os = "linux")]
fn thread_cpu_time() -> Duration {
    #[repr(C)]
    struct Timespec {
        tv_sec: i64,
        tv_nsec: i64,
    }
    extern "C" {
        fn clock_gettime(clk: i32, tp: *mut Timespec) -> i32;
    }
    const CLOCK_THREAD_CPUTIME_ID: i32 = 3;
    let mut t = Timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime writes one timespec into `t`, which outlives the call.
    let rc = unsafe { clock_gettime(CLOCK_THREAD_CPUTIME_ID, &mut t) };
    assert_eq!(rc, 0, "clock_gettime(CLOCK_THREAD_CPUTIME_ID)");
    Duration::new(t.tv_sec as u64, t.tv_nsec as u32)
}

#[cfg(not(target_os = "linux"))]
fn thread_cpu_time() -> Duration {
    unimplemented!("--clock cpu needs Linux; use --clock wall")
}

impl Stamp {
    fn now(cpu: bool) -> Stamp {
        if cpu {
            Stamp::Cpu(thread_cpu_time())
        } else {
            Stamp::Wall(Instant::now())
        }
    }

    /// Milliseconds since `self`.
    fn ms(self) -> f64 {
        match self {
            Stamp::Wall(t) => ms(t.elapsed()),
            Stamp::Cpu(t) => ms(thread_cpu_time().saturating_sub(t)),
        }
    }
}

type Plan = Arc<TypedSimplePlan>;

/// As `src/runtime/net.rs` `load_plan`, its process-wide tract setting included
/// (`TRACT_KEPT_PACK_BYTES=0` unless the environment sets it: run with
/// `TRACT_KEPT_PACK_BYTES=67108864` for tract's default).
fn load_plan(path: &Path, inputs: &[Vec<usize>]) -> Result<Plan> {
    let _ = tract_onnx::tract_core::knobs::set_config_global("TRACT_KEPT_PACK_BYTES", "0");
    let mut model = tract_onnx::onnx()
        .model_for_path(path)
        .with_context(|| format!("loading {}", path.display()))?;
    for (i, shape) in inputs.iter().enumerate() {
        model = model.with_input_fact(i, f32::fact(shape.clone()).into())?;
    }
    pointst3r::runtime::optimize::optimize(model, Default::default())?.into_runnable()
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

fn out_shapes(node: &TypedNode) -> String {
    node.outputs
        .iter()
        .map(|o| format!("{:?}", o.fact.shape.as_concrete().unwrap_or(&[])))
        .collect::<Vec<_>>()
        .join(",")
}

type Inputs = (PathBuf, Vec<Vec<usize>>, TVec<TValue>);

/// The graph's path, input shapes and realistic inputs: noise images -> encoder -> decoder ->
/// pointmap.
fn bundle_inputs(dir: &Path, graph: &str) -> Result<Inputs> {
    let bundle = Bundle::open_with(dir, false)?;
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
    let enc_in = shapes_of("encoder")?;
    let inputs: TVec<TValue> = if graph == "encoder" {
        tvec!(noise(&enc_in[0], 1))
    } else {
        let enc = load_plan(&path_of("encoder")?, &enc_in)?;
        let mut st = enc.spawn()?;
        let t1 = st.run(tvec!(noise(&enc_in[0], 1)))?.remove(0);
        let t2 = st.run(tvec!(noise(&enc_in[0], 2)))?.remove(0);
        if graph == "decoder" {
            tvec!(t1, t2)
        } else {
            let dec = load_plan(&path_of("decoder")?, &shapes_of("decoder")?)?;
            let outs = dec.spawn()?.run(tvec!(t1.clone(), t2.clone()))?;
            let names = &spec("decoder")?.outputs;
            let pos = |n: &str| {
                names
                    .iter()
                    .position(|t| t.name == n)
                    .context(n.to_string())
            };
            tvec!(
                t1,
                t2,
                outs[pos("hooks1")?].clone(),
                outs[pos("hooks2")?].clone()
            )
        }
    };
    Ok((path_of(graph)?, shapes_of(graph)?, inputs))
}

fn main() -> Result<()> {
    let a = Args::parse();
    if a.runs == 0 {
        bail!("--runs must be at least 1");
    }
    let t0 = Instant::now();
    let (path, shapes, inputs) = match &a.onnx {
        Some(p) => {
            let shapes: Vec<Vec<usize>> = a
                .input_shape
                .iter()
                .map(|s| s.split(',').map(|d| d.trim().parse()).collect())
                .collect::<std::result::Result<_, _>>()
                .context("--input-shape: comma-separated dimensions")?;
            let inputs = shapes
                .iter()
                .enumerate()
                .map(|(i, s)| noise(s, i as u32 + 1))
                .collect();
            (p.clone(), shapes, inputs)
        }
        None => bundle_inputs(a.model.as_deref().expect("clap"), &a.graph)?,
    };
    let t_load = Instant::now();
    let plan = load_plan(&path, &shapes)?;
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
                out_shapes(n),
                n.op().info()?.join("; ")
            );
        }
    }

    let cpu = match a.clock.as_str() {
        "cpu" => true,
        "wall" => false,
        c => bail!("--clock {c}: expected cpu or wall"),
    };
    let mut state = plan.spawn()?;
    for _ in 0..a.warmup {
        state.run(inputs.clone())?;
    }
    if a.time_only {
        let mut t: Vec<f64> = (0..a.runs)
            .map(|_| {
                let t = Stamp::now(cpu);
                state.run(inputs.clone()).map(|_| t.ms())
            })
            .collect::<TractResult<_>>()?;
        let min = t.iter().cloned().fold(f64::INFINITY, f64::min);
        println!(
            "{{\"graph\": \"{}\", \"clock\": \"{}\", \"median_ms\": {:.3}, \"min_ms\": {:.3}, \"runs\": {}}}",
            a.graph,
            a.clock,
            median(&mut t),
            min,
            a.runs
        );
        return Ok(());
    }
    // Plain runs (no per-node hook), interleaved with the profiled ones below so that both see
    // the same machine load.
    let mut plain = Vec::with_capacity(a.runs);
    let mut profiled = Vec::with_capacity(a.runs);
    let nodes = model.nodes().len();
    let mut per_node: Vec<Vec<f64>> = vec![Vec::with_capacity(a.runs); nodes];
    for _ in 0..a.runs {
        let t = Stamp::now(cpu);
        state.run(inputs.clone())?;
        plain.push(t.ms());

        let mut times = vec![0f64; nodes];
        let t = Stamp::now(cpu);
        state.run_plan_with_eval(
            inputs.clone(),
            |ctx: &EvalContext, st: Option<&mut (dyn OpState + 'static)>, node: &TypedNode, ins| {
                let t = Stamp::now(cpu);
                let r = eval(ctx, st, node, ins);
                times[node.id] += t.ms();
                r
            },
        )?;
        profiled.push(t.ms());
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
        "{} ({} nodes in plan, {} clock): plain run median {:.2} ms (min {:.2}), profiled run median {:.2} ms, sum of node medians {:.2} ms, {} runs",
        a.graph,
        plan.order_without_consts().len(),
        a.clock,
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
            out_shapes(n),
            n.op().info()?.join("; ")
        );
    }
    Ok(())
}
