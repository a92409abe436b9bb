//! Minimal YAML reader for EuRoC sensor.yaml.
