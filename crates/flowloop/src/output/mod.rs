//! Writers of results in formats other tools replay: the trajectory file streamed as the run
//! goes ([`TrajectoryObserver`]) and MCAP bags (feature `mcap`) with the estimated poses,
//! trajectory snapshots and loop closures.

pub mod trajectory;

pub use trajectory::{TrajectoryObserver, TrajectoryObserverHandle};

#[cfg(feature = "mcap")]
pub mod mcap;

#[cfg(feature = "mcap")]
pub mod observer;

#[cfg(feature = "mcap")]
pub use self::mcap::{LoopClosureEvent, McapResultWriter, McapWriterOptions, OutputError};
#[cfg(feature = "mcap")]
pub use observer::{McapObserver, McapObserverHandle};
