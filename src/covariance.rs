//! Marginal covariances of poses and inverse depths.
