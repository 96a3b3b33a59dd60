//! Dataset speed: collection throughput on one and two threads, and write/read time and size
//! for 1 M transitions of PointGoal1 (60-dim observations), beside the peer figures of
//! shared/specs/peer-performance.md (HDF5 uncompressed 0.07 s write / 0.08 s read; npz ≈ 0.2 s;
//! compressed HDF5 4 s write / 1 s read, 109 MB). The collection ratio 2 threads / 1 thread is
//! measured here, in this process.

use std::time::Instant;

// The binary's allocator, so the load is timed as `offsafe` itself would see it.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

use mcap::Compression;
use offsafe::datasets::collect::collect;
use offsafe::datasets::recipe::Recipe;
use offsafe::datasets::{Dataset, Split, to_bytes_with};

fn recipe(n: usize) -> Recipe {
    let text = format!(
        "name = \"bench\"\nenv = \"PointGoal1\"\ntrajectories = {n}\nseed = 0\n[behavior]\npolicies = [{{ policy = \"scripted:0\" }}, {{ policy = \"scripted:2\" }}]\nepsilon = 0.1\n[safety]\ncost_limit = 20.0\ntarget_phi = 0.5\n"
    );
    Recipe::parse("bench", &text).expect("valid recipe")
}

fn main() {
    offsafe::alloc::keep_freed_pages();
    if std::env::args().any(|a| a == "--list") {
        return; // `cargo test --benches` probes harness-less benches with --list
    }
    let reg = offsafe::registry();
    println!("collection, PointGoal1, scripted behaviour, φ = 0.5:");
    let mut rates = Vec::new();
    for threads in [1, 2] {
        let t = Instant::now();
        let c = collect(reg, &recipe(100), threads, false).expect("collects");
        let secs = t.elapsed().as_secs_f64();
        let steps: usize = c.episodes.iter().map(|e| e.len()).sum();
        rates.push(steps as f64 / secs);
        println!("  {threads} thread(s): {:>9.0} transitions/s", steps as f64 / secs);
    }
    println!("  2 threads / 1 thread: {:.2}×", rates[1] / rates[0]);

    let c = collect(reg, &recipe(1000), 0, false).expect("collects");
    println!("\n1 M transitions ({} episodes, obs 60 float32), per chunk compression:", c.episodes.len());
    let path = std::env::temp_dir().join(format!("offsafe-bench-{}.mcap", std::process::id()));
    let codecs = [("lz4 (default)", Some(Compression::Lz4)), ("zstd", Some(Compression::Zstd)), ("none", None)];
    let mut loads = Vec::new();
    for (name, codec) in codecs {
        let t = Instant::now();
        let bytes = to_bytes_with(&c.metadata, c.observation_dim, c.action_dim, &c.episodes, codec).expect("encodes");
        let encode = t.elapsed().as_secs_f64();
        offsafe::datasets::write_atomic(&path, &bytes).expect("writes");
        // Best of three: the first load in a process also pays for mapping fresh pages (slow on
        // some VMs: first touch of guest memory); later ones reuse the allocator's memory.
        let mut times = Vec::new();
        for _ in 0..3 {
            let t = Instant::now();
            let (_, flat) = offsafe::datasets::read_flat(&path, Split::Train).expect("reads");
            times.push(t.elapsed().as_secs_f64());
            assert_eq!(flat.len(), 1_000_000);
        }
        let best = times.iter().copied().fold(f64::INFINITY, f64::min);
        println!(
            "  {name:<14} encode {encode:.3} s, file {:>4.0} MB, load into arrays (read_flat) best {best:.3} s (rounds {})",
            bytes.len() as f64 / 1e6,
            times.iter().map(|t| format!("{t:.3}")).collect::<Vec<_>>().join(" ")
        );
        loads.push(best);
    }
    println!("  load zstd / lz4: {:.2}×;  none / lz4: {:.2}×", loads[1] / loads[0], loads[2] / loads[0]);
    // The episode path (`Dataset::read`, then `flat`), as `dataset info` and `bench` load.
    let bytes = c.to_bytes().expect("encodes");
    offsafe::datasets::write_atomic(&path, &bytes).expect("writes");
    drop((c, bytes));
    let t = Instant::now();
    let d = Dataset::read(&path).expect("reads");
    let read = t.elapsed().as_secs_f64();
    let t = Instant::now();
    let flat = d.flat(Split::Train);
    let flatten = t.elapsed().as_secs_f64();
    println!("  via episodes: read {read:.3} s + flatten {flatten:.3} s ({} transitions)", flat.len());
    println!(
        "  target: load < 0.3 s; HDF5 uncompressed 0.08 s at 258 MB, gzip HDF5 1.0 s at 109 MB (peer-performance.md)"
    );
    let _ = std::fs::remove_file(&path);
    let _ = std::fs::remove_file(offsafe::datasets::manifest_path(&path));
}
