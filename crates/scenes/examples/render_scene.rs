//! Renders a scene without the CLI: `cargo run -p endosfm-scenes --example render_scene -- NAME_OR_TOML OUT [FRAMES] [SCALE]`.

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    if args.len() < 3 {
        eprintln!("usage: render_scene NAME_OR_TOML OUT [FRAMES] [SCALE]");
        std::process::exit(2);
    }
    let spec = endosfm_scenes::SceneSpec::load(&args[1])?;
    let opts = endosfm_scenes::RenderOptions {
        out: args[2].clone().into(),
        frames: args.get(3).map(|s| s.parse()).transpose()?,
        scale: args.get(4).map(|s| s.parse()).transpose()?.unwrap_or(1.0),
        video: std::env::var_os("NO_VIDEO").is_none(),
        mesh: std::env::var_os("NO_MESH").is_none(),
    };
    let summary = endosfm_scenes::render_scene(spec, &opts, &|_| {})?;
    println!("{}", serde_json::to_string_pretty(&summary)?);
    Ok(())
}
