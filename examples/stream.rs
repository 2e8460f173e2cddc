//! The streaming tracker API: frames are fed one at a time, as from a camera.
//!
//!   cargo run --release --example stream -- [FRAMES_DIR] [BUNDLE]
//!
//! Tracks a 4x4 grid from the first frame and prints each point as its frame arrives.

use std::path::PathBuf;

use pointst3r::{Bundle, Network, PointTracker, Query, TrackerOptions};

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let frames = PathBuf::from(args.next().unwrap_or_else(|| "assets/clip".into()));
    let bundle = PathBuf::from(
        args.next()
            .unwrap_or_else(|| "models/pointst3r-small".into()),
    );
    let net = Network::load(&Bundle::open(&bundle)?)?;
    let source = pointst3r::io::frames::FrameSource::open(&frames)?;
    let (w, h) = source.size();
    let queries: Vec<Query> = pointst3r::io::tracks::grid_queries(4, 0, (w, h));
    let mut tracker = PointTracker::new(net.into(), (w, h), &queries, TrackerOptions::default())?;
    for frame in source.frames()? {
        let start = std::time::Instant::now();
        let t = tracker.push_frame(&frame?)?;
        let p = tracker.frame(t).expect("the newest frame is kept");
        let visible = p.iter().filter(|p| p.visible).count();
        println!(
            "frame {t:3}: query 0 at ({:6.1}, {:6.1}) score {:.3}; {visible}/{} visible; {:.0} ms",
            p[0].x,
            p[0].y,
            p[0].score,
            p.len(),
            start.elapsed().as_secs_f64() * 1e3
        );
    }
    Ok(())
}
