//! Who drives an episode: the privileged expert, the EnDfuser model, the waypoint oracle, and the perturbed expert
//! of recovery data.
pub mod expert;
pub mod model;
pub mod oracle;
pub mod perturb;

pub use expert::ExpertAgent;
