//! Renders single frames (fresh auto-exposure) to inspect a scene at given times:
//! `cargo run -p endosfm-scenes --example render_frame -- NAME_OR_TOML OUT_DIR FRAME...`.

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    if args.len() < 4 {
        eprintln!("usage: render_frame NAME_OR_TOML OUT_DIR FRAME...");
        std::process::exit(2);
    }
    let scene = endosfm_scenes::Scene::new(endosfm_scenes::SceneSpec::load(&args[1])?, 1.0)?;
    std::fs::create_dir_all(&args[2])?;
    for f in &args[3..] {
        let k: usize = f.parse()?;
        let frame = endosfm_scenes::Renderer::new(&scene).render(k);
        frame
            .image
            .save(std::path::Path::new(&args[2]).join(format!("frame_{k:06}.png")))?;
        let c = frame.cam_from_world.center();
        println!(
            "frame {k}: t = {:.2} s, centre ({:.1}, {:.1}, {:.1}), exposure {:.3e}",
            frame.time, c.x, c.y, c.z, frame.exposure
        );
    }
    Ok(())
}
