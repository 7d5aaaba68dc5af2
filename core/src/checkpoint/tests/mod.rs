//! Tests of checkpoint loading: the real golden files, hand-made broken
//! archives for every error, and property tests that no input panics.

mod broken;
mod fuzz;
mod real_files;
mod support;
