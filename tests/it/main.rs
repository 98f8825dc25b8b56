//! The one integration-test binary (modules link once).

mod control_vectors;
