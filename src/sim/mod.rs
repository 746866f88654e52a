//! The synthetic driving world (issue 4), built up from its sensor geometry: boxes on a ground plane, ray-cast
//! camera and LiDAR in the TF++ rig; seeded towns and routes; vehicle dynamics, IDM traffic, light cycles,
//! pedestrians and the rule-based expert; infraction detection. Datasets, bags, scenarios and closed-loop scoring
//! are still to come.
pub mod geometry;
pub mod sensors;
pub mod town;
pub mod pictures;
pub mod dynamics;
pub mod world;
pub mod dataset;
pub mod episode;
pub mod scenarios;
pub mod model_agent;
