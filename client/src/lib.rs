//! Client for the `a4a.v1` policy API.
