//! Synthetic EuRoC-style sequences with an emulated learned front end.
