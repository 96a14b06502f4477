//! The numbers that name frames and keyframes: two types, so that one cannot be passed for the
//! other.
//!
//! - [`FrameIndex`]: the 0-based position of a frame in its sequence (the frame counter of a
//!   source, or of the caller's own loop): what trajectories, loop closures and keyframe lists
//!   are keyed by.
//! - [`KeyframeId`]: the number of a keyframe in insertion order (0, 1, 2, ...): its node in
//!   the keyframe graph and its row in a loop closer's database.

/// A `usize` counter newtype: `get`, `next`, `+ n`, conversions from and to `usize`, `Display`
/// as the number, and serde as the number.
macro_rules! counter {
    ($(#[$doc:meta])* $name:ident, $what:literal) => {
        $(#[$doc])*
        #[derive(
            Clone,
            Copy,
            Debug,
            Default,
            PartialEq,
            Eq,
            PartialOrd,
            Ord,
            Hash,
            serde::Serialize,
            serde::Deserialize,
        )]
        #[serde(transparent)]
        pub struct $name(pub usize);

        impl $name {
            #[doc = concat!("The ", $what, " as a `usize`.")]
            #[must_use]
            pub const fn get(self) -> usize {
                self.0
            }

            #[doc = concat!("The ", $what, " after this one.")]
            #[must_use]
            pub const fn next(self) -> Self {
                Self(self.0 + 1)
            }
        }

        impl From<usize> for $name {
            fn from(n: usize) -> Self {
                Self(n)
            }
        }

        impl From<$name> for usize {
            fn from(n: $name) -> Self {
                n.0
            }
        }

        #[doc = concat!("`", stringify!($name), " + n`: the ", $what, " `n` later.")]
        impl std::ops::Add<usize> for $name {
            type Output = Self;

            fn add(self, n: usize) -> Self {
                Self(self.0 + n)
            }
        }

        impl std::ops::AddAssign<usize> for $name {
            fn add_assign(&mut self, n: usize) {
                self.0 += n;
            }
        }

        #[doc = concat!("`later - earlier`: the number of ", $what, "s between two.")]
        impl std::ops::Sub for $name {
            type Output = usize;

            fn sub(self, earlier: Self) -> usize {
                self.0 - earlier.0
            }
        }

        impl std::fmt::Display for $name {
            fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                self.0.fmt(f)
            }
        }
    };
}

counter!(
    /// The 0-based position of a frame in its sequence. A keyframe is named by the
    /// `FrameIndex` of its frame in results meant for a user (loop closures, keyframe lists).
    ///
    /// ```
    /// use flowloop_io::ids::FrameIndex;
    ///
    /// let i = FrameIndex(41).next();
    /// assert_eq!(i, FrameIndex::from(42));
    /// assert_eq!(i - FrameIndex(40), 2);
    /// assert_eq!(FrameIndex(40) + 2, i);
    /// assert_eq!(format!("frame {i}"), "frame 42");
    /// assert_eq!(serde_json::to_string(&i)?, "42");
    /// # Ok::<(), serde_json::Error>(())
    /// ```
    FrameIndex,
    "frame"
);

counter!(
    /// The number of a keyframe in insertion order: its node in the keyframe graph
    /// (`flowloop::pipeline::GraphEdge`) and its row in a loop closer's database.
    ///
    /// ```
    /// use flowloop_io::ids::KeyframeId;
    ///
    /// let first = KeyframeId::default();
    /// assert_eq!(first.next(), KeyframeId(1));
    /// assert_eq!(first + 2, KeyframeId(2));
    /// assert_eq!(usize::from(KeyframeId(7)), 7);
    /// assert_eq!(format!("keyframe {}", KeyframeId(3)), "keyframe 3");
    /// ```
    KeyframeId,
    "keyframe"
);
