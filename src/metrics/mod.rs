//! Planning metrics computed on the host: the PDM-style proposal scorer (`pdm`), the
//! displacement error (`ade`), the Waymo rater feedback score (`rfs`) and the scene-token
//! diagnostics (`tokens`).
pub mod ade;
pub mod pdm;
pub mod rfs;
pub mod tokens;
