//! Prints the per-terrain statistics of the real data and of a simulated cohort.
//! `cargo run -p exo-sim --example realism_probe -- <gt-hipexo folder> [minutes] [seed]`
use exo_sim::{import, realism, simulate_subject, SimConfig};

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let src = std::path::PathBuf::from(&args[1]);
    let minutes: f64 = args.get(2).map(|s| s.parse().unwrap()).unwrap_or(9.0);
    let seed: u64 = args.get(3).map(|s| s.parse().unwrap()).unwrap_or(1);
    let mut real = Vec::new();
    for f in import::gt_hipexo_files(&src).unwrap() {
        real.extend(import::read_gt_hipexo_subject(&f).unwrap());
    }
    let rs = realism::terrain_stats(&real);
    let cfg = SimConfig {
        layout: "hipexo10".into(),
        subjects: 8,
        minutes,
        seed,
        session_minutes: 0.5,
        ..Default::default()
    };
    let mut sim = Vec::new();
    for k in 0..8 {
        simulate_subject(&cfg, k, |r| {
            sim.push(r);
            Ok(())
        })
        .unwrap();
    }
    let ss = realism::terrain_stats(&sim);
    let (figs, pass) = realism::compare(&rs, &ss);
    println!("{}", realism::markdown_table(&figs));
    println!("pass = {pass}");
}
