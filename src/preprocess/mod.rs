//! Sensor buffers → model inputs. Takes plain slices and layouts (no ROS types), so the node, the CLI, the
//! simulator and the sample set all go through this one code path.
mod error;
pub mod files;
pub mod image;
pub mod lidar;

pub use error::PreprocessError;
pub use image::{Encoding, ImagePreprocessor, ImageView};
pub use lidar::{CloudStats, CloudView, LidarConfig, LidarPreprocessor, PointField, Pose2};

