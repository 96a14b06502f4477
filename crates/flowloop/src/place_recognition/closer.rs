//! The loop closer used by the pipeline: global-descriptor retrieval (any [`Describer`]: the raw
//! thumbnail baseline or the distilled student) followed by geometric verification
//! ([`verify_pair`]).
//!
//! Per keyframe it keeps one global descriptor and the keyframe's ORB features with their
//! local-map points ([`KeyframeFeatures`]); no image. Memory therefore grows with the number of
//! keyframes only (about `4 d + 56 n_orb` bytes each: 120 KB with the raw 64 x 32 descriptor and
//! the default 2,000 ORB keypoints, 250 MB for 2,000 keyframes; fewer keypoints trade recall for
//! memory, see [`VerifyParams::orb_keypoints`]).

use super::verify::{KeyframeFeatures, Rejection, VerifyParams, verify_pair};
use super::{
    Describer, DescriptorDatabase, EntryMeta, KeyframeInfo, LoopCloser, LoopClosure, PlaceError,
    QueryOptions, RawDescriptor, RejectedCandidate, SpatialGate, TemporalWindow,
};
use crate::geometry::Sim3;
use crate::input::Frame;

/// Parameters of [`DescriptorLoopCloser`].
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LoopCloserParams {
    /// Retrieval candidates verified per keyframe.
    pub candidates: usize,
    /// Smallest retrieval cosine of a candidate.
    pub min_score: f32,
    /// Keyframes recorded within this many seconds of the query are not candidates.
    pub exclude_recent_s: f64,
    /// The most recent keyframes that are never candidates (whatever their time).
    pub exclude_recent_keyframes: usize,
    /// Only candidates whose current position estimate lies within this radius (odometry
    /// units) of the query's; `None` disables spatial gating.
    pub spatial_radius: Option<f64>,
    /// Most loops accepted per keyframe (best retrieval score first).
    pub max_loops_per_keyframe: usize,
    /// Feature extraction and verification.
    pub verify: VerifyParams,
}

impl Default for LoopCloserParams {
    fn default() -> Self {
        Self {
            candidates: 5,
            min_score: 0.0,
            exclude_recent_s: 5.0,
            exclude_recent_keyframes: 10,
            spatial_radius: None,
            max_loops_per_keyframe: 1,
            verify: VerifyParams::default(),
        }
    }
}

/// Counters of what the closer did.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct CloserStats {
    /// Keyframes processed.
    pub keyframes: usize,
    /// Candidates verified.
    pub candidates: usize,
    /// Loops accepted.
    pub accepted: usize,
    /// Rejections by ORB match count.
    pub rejected_matches: usize,
    /// Rejections by the 5-point stage.
    pub rejected_essential: usize,
    /// Rejections by the 3-D/3-D stage.
    pub rejected_points: usize,
    /// Rejections by rotation disagreement.
    pub rejected_rotation: usize,
}

/// Retrieval + verification loop closer (see the [module docs](self)).
pub struct DescriptorLoopCloser {
    describer: Box<dyn Describer>,
    params: LoopCloserParams,
    database: DescriptorDatabase,
    features: Vec<KeyframeFeatures>,
    /// `world_from_kf` of each keyframe when it was added.
    poses: Vec<Sim3>,
    stats: CloserStats,
    /// Candidates the last keyframe rejected.
    rejected: Vec<RejectedCandidate>,
    name: &'static str,
}

impl DescriptorLoopCloser {
    /// A closer with the raw thumbnail descriptor.
    pub fn raw(params: LoopCloserParams) -> Self {
        Self::new(Box::new(RawDescriptor::default()), params)
    }

    /// A closer with the distilled student of `weights` (`None`: the shipped
    /// `weights/vpr/student.safetensors`, compiled into the library).
    ///
    /// # Errors
    /// [`PlaceError`] if the weights cannot be loaded.
    #[cfg(feature = "learned")]
    pub fn student(
        weights: Option<&std::path::Path>,
        params: LoopCloserParams,
    ) -> Result<Self, PlaceError> {
        use super::learned::LearnedDescriber;
        let describer = match weights {
            Some(path) => LearnedDescriber::load_student(path)?,
            None => LearnedDescriber::shipped_student()?,
        };
        Ok(Self::new(Box::new(describer), params))
    }

    /// A closer with any descriptor.
    pub fn new(describer: Box<dyn Describer>, params: LoopCloserParams) -> Self {
        let dim = describer.dim();
        let name = match describer.name() {
            "raw" => "raw+orb",
            "student" => "student+orb",
            "triple" => "triple+orb",
            _ => "descriptor+orb",
        };
        Self {
            describer,
            params,
            database: DescriptorDatabase::new(dim),
            features: Vec::new(),
            poses: Vec::new(),
            stats: CloserStats::default(),
            rejected: Vec::new(),
            name,
        }
    }

    /// What the closer did so far.
    pub fn stats(&self) -> &CloserStats {
        &self.stats
    }

    /// The descriptor database.
    pub fn database(&self) -> &DescriptorDatabase {
        &self.database
    }

    /// The features kept for keyframe number `id`.
    pub fn features(&self, id: usize) -> Option<&KeyframeFeatures> {
        self.features.get(id)
    }

    /// Bytes held per keyframe store (descriptors, metadata, features).
    pub fn memory_bytes(&self) -> usize {
        self.database.memory_bytes()
            + self
                .features
                .iter()
                .map(KeyframeFeatures::memory_bytes)
                .sum::<usize>()
    }
}

impl LoopCloser for DescriptorLoopCloser {
    fn name(&self) -> &'static str {
        self.name
    }

    fn process_keyframe(
        &mut self,
        keyframe: &KeyframeInfo,
        frame: &Frame,
    ) -> Result<Vec<LoopClosure>, PlaceError> {
        let descriptor = self.describer.describe(&frame.image).map_err(|e| match e {
            PlaceError::BadFrame { message, .. } => PlaceError::BadFrame {
                index: frame.index,
                message,
            },
            other => other,
        })?;
        let gray = frame.image.to_gray();
        let mut feats =
            KeyframeFeatures::extract(frame.index, &gray, frame.intrinsics, &self.params.verify)?;
        let world_from_kf = keyframe.world_from_kf();
        if let (Some(prev), Some(prev_pose)) = (self.features.last_mut(), self.poses.last()) {
            let prev_from_self = prev_pose.inverse() * world_from_kf;
            feats.triangulate_with(prev, &prev_from_self, &self.params.verify);
        }

        let id = self.database.len();
        let p = &self.params;
        let opts = QueryOptions {
            k: p.candidates,
            temporal: Some(TemporalWindow {
                query_time: keyframe.timestamp,
                window_s: p.exclude_recent_s,
            }),
            spatial: p.spatial_radius.map(|radius| SpatialGate {
                center: keyframe.world_from_cam.translation.into(),
                radius,
            }),
            min_score: p.min_score,
            before_id: Some(id.saturating_sub(p.exclude_recent_keyframes)),
        };
        let candidates = if self.database.is_empty() {
            Vec::new()
        } else {
            self.database.query(&descriptor, &opts)?
        };
        let mut loops = Vec::new();
        let mut rejected = Vec::new();
        for c in candidates {
            if loops.len() >= p.max_loops_per_keyframe {
                break;
            }
            let Some(m) = self.features.get(c.id) else {
                continue;
            };
            self.stats.candidates += 1;
            match verify_pair(&feats, m, &p.verify) {
                Ok(v) => {
                    self.stats.accepted += 1;
                    loops.push(LoopClosure {
                        query: frame.index,
                        matched: m.frame_index,
                        matched_from_query: v.matched_from_query,
                        information: v.information,
                        score: c.score,
                        inliers: v.inliers,
                    });
                }
                Err(reason) => {
                    *match reason {
                        Rejection::FewMatches(_) => &mut self.stats.rejected_matches,
                        Rejection::Essential(_) => &mut self.stats.rejected_essential,
                        Rejection::FewPoints(_) => &mut self.stats.rejected_points,
                        Rejection::RotationDisagreement(_) => &mut self.stats.rejected_rotation,
                    } += 1;
                    rejected.push(RejectedCandidate {
                        query: frame.index,
                        matched: m.frame_index,
                        score: c.score,
                        reason,
                    });
                }
            }
        }
        self.database.add(
            &descriptor,
            EntryMeta {
                label: frame.index as u64,
                timestamp: keyframe.timestamp,
                position: Some(keyframe.world_from_cam.translation.into()),
            },
        )?;
        self.features.push(feats);
        self.poses.push(world_from_kf);
        self.stats.keyframes += 1;
        self.rejected = rejected;
        loops.sort_by_key(|l| (l.matched, l.query));
        Ok(loops)
    }

    fn take_rejected(&mut self) -> Vec<RejectedCandidate> {
        std::mem::take(&mut self.rejected)
    }

    /// The stored (unit) retrieval descriptor: the normalised thumbnail for the raw closer.
    fn descriptor(&self, id: usize) -> Option<&[f32]> {
        self.database.descriptor(id)
    }
}
