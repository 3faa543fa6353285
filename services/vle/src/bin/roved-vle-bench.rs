//! `roved-vle-bench`: frames embedded per second by each image backbone at
//! its resolution (ViT-B/32 and RN50 at 224 px, the paper-size models with
//! random weights: speed does not depend on the weights), on 1 thread and
//! on all cores, and the memory one cached frame embedding takes.

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use candle_transformers::models::clip::{ClipConfig, ClipModel};
use clap::Parser;
use roved_vle::rn50::{ModifiedResNet, ResNetConfig};
use std::time::Instant;

#[derive(Parser)]
#[command(about = "Image-embedding throughput of the VLE backbones")]
struct Args {
    /// Frames per batch.
    #[arg(long, default_value_t = 16)]
    batch: usize,
    /// Timed batches per backbone and thread count.
    #[arg(long, default_value_t = 3)]
    reps: usize,
}

fn time(reps: usize, mut f: impl FnMut() -> candle_core::Result<()>) -> candle_core::Result<f64> {
    f()?; // warm-up
    let t = Instant::now();
    for _ in 0..reps {
        f()?;
    }
    Ok(t.elapsed().as_secs_f64() / reps as f64)
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    let dev = Device::Cpu;
    let pixels = Tensor::randn(0f32, 1f32, (args.batch, 3, 224, 224), &dev)?;
    let vm = VarMap::new();
    let vit = ClipModel::new(VarBuilder::from_varmap(&vm, DType::F32, &dev), &ClipConfig::vit_base_patch32())?;
    let vm2 = VarMap::new();
    let rn50 = ModifiedResNet::new(VarBuilder::from_varmap(&vm2, DType::F32, &dev).pp("visual"), &ResNetConfig::rn50())?;
    let cores = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
    println!("image embedding throughput, batch {}, {} timed batches, 224 px (machine: {cores} cores)", args.batch, args.reps);
    println!("{:<18} {:>8} {:>12} {:>16} {:>14}", "backbone", "threads", "frames/s", "frames/s/core", "bytes/frame");
    for threads in [1, cores] {
        // candle's CPU kernels read the thread count per call.
        std::env::set_var("RAYON_NUM_THREADS", threads.to_string());
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build()?;
        for (name, dim, f) in [
            ("clip-vit-b32", 512usize, &(|| vit.get_image_features(&pixels).map(|_| ())) as &(dyn Fn() -> candle_core::Result<()> + Sync)),
            ("clip-rn50 / liv", 1024, &(|| rn50.forward(&pixels).map(|_| ()))),
        ] {
            let s = pool.install(|| time(args.reps, f))?;
            let fps = args.batch as f64 / s;
            println!("{name:<18} {threads:>8} {fps:>12.1} {:>16.1} {:>14}", fps / threads as f64, dim * 4);
        }
    }
    Ok(())
}
