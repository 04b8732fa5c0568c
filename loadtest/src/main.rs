//! Open-loop load generator for a4a.

fn main() {}
