//! Dense bundle adjustment.
