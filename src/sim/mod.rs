//! The synthetic driving world (issue 4), built up from its sensor geometry: boxes on a ground plane, ray-cast
//! camera and LiDAR in the TF++ rig; seeded towns and routes; vehicle dynamics, IDM traffic, light cycles,
//! pedestrians and the rule-based expert; infraction detection; scripted scenarios; TF++-layout datasets and bags;
//! closed-loop episodes scored like CARLA leaderboard 1.0, driven by the expert, the model or the waypoint oracle.
pub mod geometry;
pub mod sensors;
pub mod bev;
pub mod town;
pub mod pictures;
pub mod dynamics;
pub mod world;
pub mod criteria;
pub mod dataset;
pub mod episode;
pub mod scenarios;
pub mod model_agent;
pub mod oracle_agent;
pub mod perturb;
