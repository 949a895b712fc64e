//! Terminal front ends that the rest of the library does not depend on.

pub mod watch;
