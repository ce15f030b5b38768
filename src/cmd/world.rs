use std::path::PathBuf;

use anyhow::Context as _;
use clap::Args;
use depthgen_gen::config::GenConfig;
use depthgen_gen::sequence::SequencePlan;
use depthgen_gen::world::{Family, World};

/// Write a procedural world as MJCF.
#[derive(Debug, Args)]
#[command(
    after_help = "Example:\n  depthgen world --seed 7 --family warehouse --out world.xml\n  python3 -m mujoco.viewer --mjcf world.xml"
)]
pub struct WorldArgs {
    /// World seed: the same seed gives the same world.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// World family (corridor, room, warehouse); drawn from the seed when left out.
    #[arg(long)]
    family: Option<Family>,
    /// Obstacle density multiplier.
    #[arg(long, default_value_t = 1.0)]
    clutter: f64,
    /// Add the quadrotor at the start of a planned flight.
    #[arg(long)]
    with_drone: bool,
    /// With --with-drone: the scene of sequence I of a `gen --seed SEED` dataset (default
    /// settings), the drone at the start of its flight.
    #[arg(long, default_value_t = 0, requires = "with_drone")]
    sequence: u32,
    /// Output MJCF file.
    #[arg(long, default_value = "world.xml")]
    out: PathBuf,
}

pub fn run(args: &WorldArgs) -> anyhow::Result<()> {
    let mut cfg = GenConfig::default();
    cfg.world.clutter = args.clutter;
    if let Some(f) = args.family {
        cfg.world.families = vec![f];
    }
    cfg.validate()?;
    let xml = if args.with_drone {
        cfg.seed = args.seed;
        SequencePlan::new(&cfg, args.sequence)?.scene_mjcf(&cfg)
    } else {
        let family = args.family.unwrap_or(Family::ALL[(args.seed % 3) as usize]);
        World::generate(args.seed, family, &cfg.world).to_mjcf()
    };
    depthgen_datasets::fsio::write_atomic(&args.out, xml.as_bytes())
        .with_context(|| format!("writing {}", args.out.display()))?;
    outln!("wrote {}", args.out.display());
    Ok(())
}
