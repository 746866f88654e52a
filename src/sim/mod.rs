//! The synthetic driving world (issue 4), built up from its sensor geometry: boxes on a ground plane, ray-cast
//! camera and LiDAR in the TF++ rig. Towns, traffic, the expert, datasets and closed-loop scoring build on this.
pub mod geometry;
pub mod sensors;
pub mod town;
pub mod pictures;
pub mod dynamics;
