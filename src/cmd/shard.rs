//! `--shard I/N | auto` of `gen` and `fly`: one task of an array, round robin.

use depthgen_datasets::manifest::Shard;

/// `--shard I/N`, or `auto` (resolved from the environment when the command runs).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ShardArg {
    Fixed(Shard),
    Auto,
}

pub fn parse_shard(s: &str) -> Result<ShardArg, String> {
    if s == "auto" {
        return Ok(ShardArg::Auto);
    }
    let (i, n) = s.split_once('/').ok_or("expected I/N, e.g. 0/4, or auto")?;
    let index: u32 = i
        .parse()
        .map_err(|_| format!("shard index '{i}' is not a number"))?;
    let count: u32 = n
        .parse()
        .map_err(|_| format!("shard count '{n}' is not a number"))?;
    if count == 0 || index >= count {
        return Err(format!("expected I < N and N > 0, got {index}/{count}"));
    }
    Ok(ShardArg::Fixed(Shard { index, count }))
}

/// The shard of this run: `--shard I/N`, or the cluster engine's task for `auto` (`--shards N`
/// where the engine does not say the count).
pub fn resolve_shard(
    shard: Option<ShardArg>,
    shards: Option<u32>,
) -> anyhow::Result<Option<Shard>> {
    match shard {
        None if shards.is_some() => anyhow::bail!("--shards goes with --shard auto"),
        None => Ok(None),
        Some(ShardArg::Fixed(_)) if shards.is_some() => {
            anyhow::bail!("--shards goes with --shard auto, not --shard I/N")
        }
        Some(ShardArg::Fixed(s)) => Ok(Some(s)),
        Some(ShardArg::Auto) => {
            depthgen_datasets::cluster::shard_from_env(&|k| std::env::var(k).ok(), shards)
                .map(Some)
                .map_err(anyhow::Error::msg)
        }
    }
}
