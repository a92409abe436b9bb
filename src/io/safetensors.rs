//! safetensors container.
