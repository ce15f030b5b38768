//! Integration tests of the generator: rendering against mj_ray, determinism, resume,
//! shards + merge, and the errors users see. Small image sizes keep them quick.

mod depth;
mod labels;
mod runs;
