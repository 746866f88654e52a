//! Why a sensor buffer could not become a model input; `class` names it for the node's malformed counters.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PreprocessError {
    #[error("unknown image encoding `{0}` (supported: rgb8, bgr8, rgba8, bgra8, mono8)")]
    UnknownEncoding(String),
    #[error("row step {step} is smaller than the row's {min} bytes")]
    StepTooSmall { step: u64, min: u64 },
    #[error("data has {len} bytes, the header declares {need}")]
    DataTooShort { len: u64, need: u64 },
    #[error("zero-size message")]
    ZeroSize,
    #[error("{what} {value} exceeds the limit {max}")]
    TooLarge { what: &'static str, value: u64, max: u64 },
    #[error("point cloud has no `{0}` field")]
    MissingField(&'static str),
    #[error("point field `{field}` has datatype {datatype}; only FLOAT32 (7) and FLOAT64 (8) are supported")]
    UnsupportedFieldType { field: &'static str, datatype: u8 },
    #[error("point field `{field}` at offset {offset} does not fit in point_step {point_step}")]
    FieldOutOfBounds { field: &'static str, offset: u32, point_step: u32 },
    #[error("{0}")]
    File(String),
}

impl PreprocessError {
    /// A short stable name for counters (the node's malformed-input classes).
    pub fn class(&self) -> &'static str {
        match self {
            Self::UnknownEncoding(_) => "unknown_encoding",
            Self::StepTooSmall { .. } => "step_too_small",
            Self::DataTooShort { .. } => "data_too_short",
            Self::ZeroSize => "zero_size",
            Self::TooLarge { .. } => "too_large",
            Self::MissingField(_) => "missing_field",
            Self::UnsupportedFieldType { .. } => "unsupported_field_type",
            Self::FieldOutOfBounds { .. } => "field_out_of_bounds",
            Self::File(_) => "file",
        }
    }
}
