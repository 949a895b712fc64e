//! Terminal front ends: the progress bars the commands draw ([`progress::Ui`]) and the live view
//! of a launch ([`watch`]).

pub mod progress;
pub mod watch;
