//! Planning metrics computed on the host: the PDM-style proposal scorer (`pdm`).
pub mod pdm;
