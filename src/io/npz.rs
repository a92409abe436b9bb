//! NumPy `.npz` container.
