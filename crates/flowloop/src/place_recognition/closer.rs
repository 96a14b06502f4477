//! The loop closer used by the pipeline: global-descriptor retrieval (any [`Describer`]: the raw
//! thumbnail baseline or the distilled student) followed by geometric verification
//! ([`verify_pair`]).
//!
//! Per keyframe it keeps one global descriptor and the keyframe's ORB features with their
//! local-map points ([`KeyframeFeatures`]); no image. Memory therefore grows with the number of
//! keyframes only (about `4 d + 56 n_orb` bytes each: 92 KB with the raw 64 x 32 descriptor and
//! the default 1,500 ORB keypoints, 185 MB for 2,000 keyframes; see
//! [`VerifyParams::orb_keypoints`]).

use super::database::{dot, l2_normalize};
use super::topk::Match;
use super::verify::{KeyframeFeatures, Rejection, VerifyParams, verify_pair};
use super::{
    Describer, DescriptorDatabase, EntryMeta, KeyframeId, KeyframeInfo, LoopCloser, LoopClosure,
    PlaceError, QueryOptions, RawDescriptor, RejectedCandidate, SpatialGate, TemporalWindow,
};
use crate::geometry::{Sim3, Vec3};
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
    /// Keyframes proposed by the trajectory estimate rather than by appearance: after the
    /// retrieval candidates, up to this many of the keyframes nearest to the query's current
    /// position are verified too (nearest first; 0 disables). Only keyframes within
    /// [`Self::nearby_drift`] of the path travelled since them are eligible, so the search
    /// widens as the odometry's drift can grow. This finds the revisits that appearance ranks
    /// low: a street seen again from a few metres beside and 10-25 degrees off the first pass.
    pub nearby_candidates: usize,
    /// Radius of the nearby search as a fraction of the path length between the query and the
    /// candidate (in the odometry's own units, so it holds for any monocular scale): the drift
    /// the odometry is assumed to stay within. Zero, a negative value or NaN disables the
    /// nearby candidates.
    pub nearby_drift: f64,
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
            nearby_candidates: 3,
            nearby_drift: 0.1,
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

/// Wall time of the stages of one [`LoopCloser::process_keyframe`] call, milliseconds
/// ([`DescriptorLoopCloser::last_timings`]).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct CloserTimings {
    /// The global descriptor of the image.
    pub describe_ms: f64,
    /// ORB extraction and the triangulation with the previous keyframe.
    pub features_ms: f64,
    /// Retrieval from the database and the nearby candidates.
    pub retrieval_ms: f64,
    /// Verification of the candidates.
    pub verification_ms: f64,
    /// Candidates verified.
    pub verified: usize,
}

/// Retrieval + verification loop closer (see the [module docs](self)).
pub struct DescriptorLoopCloser {
    describer: Box<dyn Describer>,
    params: LoopCloserParams,
    database: DescriptorDatabase,
    features: Vec<KeyframeFeatures>,
    /// `world_from_kf` of each keyframe when it was added.
    poses: Vec<Sim3>,
    /// Path length from the first keyframe to each keyframe when it was added (the sum of the
    /// distances between consecutive keyframe positions), odometry units.
    path: Vec<f64>,
    stats: CloserStats,
    /// Candidates the last keyframe rejected.
    rejected: Vec<RejectedCandidate>,
    /// Stage times of the last keyframe.
    timings: CloserTimings,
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

    /// The shipped (or `weights`) student fused with the raw thumbnail, equal weights
    /// ([`super::FusedDescriber`]; `--loop-closure student+raw`).
    ///
    /// # Errors
    /// As [`DescriptorLoopCloser::student`].
    #[cfg(feature = "learned")]
    pub fn student_with_raw(
        weights: Option<&std::path::Path>,
        params: LoopCloserParams,
    ) -> Result<Self, PlaceError> {
        use super::learned::LearnedDescriber;
        let student = match weights {
            Some(path) => LearnedDescriber::load_student(path)?,
            None => LearnedDescriber::shipped_student()?,
        };
        let fused = super::FusedDescriber::new(vec![
            (Box::new(student) as Box<dyn Describer>, 1.0),
            (Box::new(super::RawDescriptor::default()), 1.0),
        ])?;
        Ok(Self::new(Box::new(fused), params))
    }

    /// A closer with any descriptor.
    pub fn new(describer: Box<dyn Describer>, params: LoopCloserParams) -> Self {
        let dim = describer.dim();
        let name = match describer.name() {
            "raw" => "raw+orb",
            "student" => "student+orb",
            "student+raw" => "student+raw+orb",
            "triple" => "triple+orb",
            _ => "descriptor+orb",
        };
        Self {
            describer,
            params,
            database: DescriptorDatabase::new(dim),
            features: Vec::new(),
            poses: Vec::new(),
            path: Vec::new(),
            stats: CloserStats::default(),
            rejected: Vec::new(),
            timings: CloserTimings::default(),
            name,
        }
    }

    /// What the closer did so far.
    pub fn stats(&self) -> &CloserStats {
        &self.stats
    }

    /// Stage times of the last [`LoopCloser::process_keyframe`] call.
    pub fn last_timings(&self) -> CloserTimings {
        self.timings
    }

    /// Adds a keyframe whose descriptor and features are known already (a map of an earlier
    /// session, or the copies a benchmark fills a large database with), without an image and
    /// without verifying candidates for it; later keyframes can close loops to it. The
    /// features take `keyframe`'s frame index.
    ///
    /// # Errors
    /// [`PlaceError`] if the descriptor has the wrong dimension or is not finite.
    pub fn insert(
        &mut self,
        keyframe: &KeyframeInfo,
        descriptor: &[f32],
        mut features: KeyframeFeatures,
    ) -> Result<(), PlaceError> {
        features.frame_index = keyframe.frame_index;
        let path = self.path_to(keyframe.world_from_cam.translation);
        self.store(keyframe, descriptor, features, path)
    }

    /// Adds keyframe `keyframe` (its features' frame index) with its descriptor, features and
    /// path length to the database; nothing is added if the descriptor is refused.
    fn store(
        &mut self,
        keyframe: &KeyframeInfo,
        descriptor: &[f32],
        features: KeyframeFeatures,
        path: f64,
    ) -> Result<(), PlaceError> {
        self.database.add(
            descriptor,
            EntryMeta {
                label: features.frame_index.get() as u64,
                timestamp: keyframe.timestamp,
                position: Some(keyframe.world_from_cam.translation.into()),
            },
        )?;
        self.features.push(features);
        self.poses.push(keyframe.world_from_kf());
        self.path.push(path);
        Ok(())
    }

    /// The path length from the first keyframe to a new one at `position`.
    fn path_to(&self, position: Vec3) -> f64 {
        match self.poses.last() {
            Some(prev) => self.path[self.path.len() - 1] + (position - prev.translation).norm(),
            None => 0.0,
        }
    }

    /// The descriptor database.
    pub fn database(&self) -> &DescriptorDatabase {
        &self.database
    }

    /// The features kept for keyframe `id`.
    pub fn features(&self, id: KeyframeId) -> Option<&KeyframeFeatures> {
        self.features.get(id.get())
    }

    /// The [`LoopCloserParams::nearby_candidates`] of a query at `position` after `path` units
    /// of travel: the keyframes nearest to it that `opts` admits, lie within
    /// [`LoopCloserParams::nearby_drift`] of the path since them and are not among `retrieved`,
    /// nearest first, each with its retrieval score.
    fn nearby(
        &self,
        descriptor: &[f32],
        position: Vec3,
        path: f64,
        opts: &QueryOptions,
        retrieved: &[Match],
    ) -> Vec<Match> {
        let p = &self.params;
        if p.nearby_candidates == 0
            || p.nearby_drift.is_nan()
            || p.nearby_drift <= 0.0
            || !position.iter().all(|v| v.is_finite())
        {
            return Vec::new();
        }
        let mut near: Vec<(f64, usize)> = (0..self.poses.len())
            .filter(|&id| self.database.admits(id, opts) && !retrieved.iter().any(|m| m.id == id))
            .filter_map(|id| {
                let d = (self.poses[id].translation - position).norm();
                (d <= p.nearby_drift * (path - self.path[id])).then_some((d, id))
            })
            .collect();
        near.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        near.truncate(p.nearby_candidates);
        let mut q = descriptor.to_vec();
        let unit = l2_normalize(&mut q);
        near.into_iter()
            .map(|(_, id)| Match {
                id,
                score: match (unit, self.database.descriptor(id)) {
                    (true, Some(row)) => dot(row, &q),
                    _ => 0.0,
                },
            })
            .collect()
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
        let mut t = std::time::Instant::now();
        let mut lap = || {
            let now = std::time::Instant::now();
            let ms = (now - t).as_secs_f64() * 1e3;
            t = now;
            ms
        };
        let mut timings = CloserTimings::default();
        let descriptor = self.describer.describe(&frame.image).map_err(|e| match e {
            PlaceError::BadFrame { message, .. } => PlaceError::BadFrame {
                index: frame.index,
                message,
            },
            other => other,
        })?;
        timings.describe_ms = lap();
        let gray = frame.image.to_gray();
        let mut feats =
            KeyframeFeatures::extract(frame.index, &gray, frame.intrinsics, &self.params.verify)?;
        let world_from_kf = keyframe.world_from_kf();
        if let (Some(prev), Some(prev_pose)) = (self.features.last_mut(), self.poses.last()) {
            let prev_from_self = prev_pose.inverse() * world_from_kf;
            feats.triangulate_with(prev, &prev_from_self, &self.params.verify);
        }
        timings.features_ms = lap();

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
        let mut candidates = if self.database.is_empty() {
            Vec::new()
        } else {
            self.database.query(&descriptor, &opts)?
        };
        let position = keyframe.world_from_cam.translation;
        let path = self.path_to(position);
        let nearby = self.nearby(&descriptor, position, path, &opts, &candidates);
        candidates.extend(nearby);
        timings.retrieval_ms = lap();
        // The candidates are verified one at a time in rank order, each on every core (its ORB
        // matching runs row blocks in parallel, its two-view fit the 5-point and homography
        // models side by side), until a loop is accepted: the first candidate is usually the
        // loop, and verifying a second one beside it would take half of its cores for a result
        // that is dropped (benches/loop_closer: verification 18-19 -> 9.5-10 ms per keyframe
        // against rounds of one candidate per core, the same loops).
        let mut loops = Vec::new();
        let mut rejected = Vec::new();
        for c in &candidates {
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
        timings.verification_ms = lap();
        timings.verified = loops.len() + rejected.len();
        self.timings = timings;
        self.store(keyframe, &descriptor, feats, path)?;
        self.stats.keyframes += 1;
        self.rejected = rejected;
        loops.sort_by_key(|l| (l.matched, l.query));
        Ok(loops)
    }

    fn take_rejected(&mut self) -> Vec<RejectedCandidate> {
        std::mem::take(&mut self.rejected)
    }

    /// The stored (unit) retrieval descriptor: the normalised thumbnail for the raw closer.
    fn descriptor(&self, id: KeyframeId) -> Option<&[f32]> {
        self.database.descriptor(id.get())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::{PinholeIntrinsics, Quat, Se3};
    use crate::input::FrameIndex;

    /// Position after `s` units along a 10 x 10 square loop that starts at the origin.
    fn square(s: f64) -> Vec3 {
        let s = s.rem_euclid(40.0);
        match (s / 10.0) as usize {
            0 => Vec3::new(s, 0.0, 0.0),
            1 => Vec3::new(10.0, s - 10.0, 0.0),
            2 => Vec3::new(30.0 - s, 10.0, 0.0),
            _ => Vec3::new(0.0, 40.0 - s, 0.0),
        }
    }

    /// A closer holding 40 keyframes one unit apart around the square (one per second), and
    /// the query options of a 41st keyframe at `query_s`.
    fn lap(params: LoopCloserParams, query_s: f64) -> (DescriptorLoopCloser, QueryOptions) {
        let mut c = DescriptorLoopCloser::raw(params);
        c.database = DescriptorDatabase::new(2);
        for i in 0..40u32 {
            let p = square(f64::from(i));
            let meta = EntryMeta {
                label: u64::from(i),
                timestamp: f64::from(i),
                position: Some(p.into()),
            };
            c.database
                .add(&[1.0, 0.1 * f64::from(i) as f32], meta)
                .unwrap();
            c.poses.push(Sim3::new(Quat::identity(), p, 1.0));
            c.path.push(f64::from(i));
        }
        let opts = QueryOptions {
            k: c.params.candidates,
            temporal: Some(TemporalWindow {
                query_time: query_s,
                window_s: c.params.exclude_recent_s,
            }),
            spatial: None,
            min_score: c.params.min_score,
            before_id: Some(40 - c.params.exclude_recent_keyframes),
        };
        (c, opts)
    }

    fn ids(m: &[Match]) -> Vec<usize> {
        m.iter().map(|m| m.id).collect()
    }

    #[test]
    fn inserted_keyframes_join_the_database_with_their_path_and_frame_index() {
        let mut c = DescriptorLoopCloser::raw(LoopCloserParams::default());
        let dim = c.database.dim();
        let k = PinholeIntrinsics::new(100.0, 100.0, 32.0, 24.0, 64, 48).unwrap();
        let features = KeyframeFeatures {
            frame_index: FrameIndex(999),
            intrinsics: k,
            keypoints: vec![[1.0, 2.0]],
            descriptors: vec![[7; 32]],
            points: vec![None],
        };
        let at = |id: usize, x: f64| KeyframeInfo {
            id: KeyframeId(id),
            frame_index: FrameIndex(10 * id),
            timestamp: id as f64,
            world_from_cam: Se3::new(Quat::identity(), Vec3::new(x, 0.0, 0.0)),
            local_scale: 1.0,
        };
        for (id, x) in [(0, 0.0), (1, 3.0), (2, -1.0)] {
            let d: Vec<f32> = (0..dim).map(|j| (j + id) as f32).collect();
            c.insert(&at(id, x), &d, features.clone()).unwrap();
        }
        assert_eq!(c.database.len(), 3);
        assert_eq!(c.path, vec![0.0, 3.0, 7.0]);
        assert_eq!(
            c.features(KeyframeId(2)).map(|f| f.frame_index),
            Some(FrameIndex(20))
        );
        assert_eq!(
            c.features(KeyframeId(2)).map(|f| f.descriptors.clone()),
            Some(vec![[7; 32]])
        );
        // A descriptor of the wrong size is refused and leaves the closer as it was.
        assert!(c.insert(&at(3, 5.0), &[1.0, 2.0], features).is_err());
        assert_eq!(
            (c.database.len(), c.features.len(), c.poses.len()),
            (3, 3, 3)
        );
        assert_eq!(c.path.len(), 3);
    }

    #[test]
    fn nearby_candidates_are_the_nearest_keyframes_within_the_drift_of_the_path_since_them() {
        let params = LoopCloserParams::default();
        assert_eq!((params.nearby_candidates, params.nearby_drift), (3, 0.1));
        // Back at the start after one lap (path 40.5), 0.5 units beside keyframe 0. The drift
        // gate admits keyframe j within 0.1 * (40.5 - j): keyframes 0-4 (keyframe 4 is 3.61
        // away, its gate 3.65), of which the nearest three are asked for. Keyframes 30-39 are
        // too recent.
        let (c, opts) = lap(params.clone(), 40.5);
        let q = Vec3::new(0.4, 0.3, 0.0);
        let near = c.nearby(&[1.0, 0.0], q, 40.5, &opts, &[]);
        assert_eq!(ids(&near), vec![0, 1, 2]);
        // Each carries its retrieval cosine (descriptor (1, 0.1 j) against (1, 0)).
        for m in &near {
            let j = m.id as f32;
            assert!(
                (m.score - 1.0 / (1.0 + 0.01 * j * j).sqrt()).abs() < 1e-6,
                "{m:?}"
            );
        }
        // Keyframes retrieval already proposed are not proposed twice.
        let retrieved = [Match { id: 1, score: 0.9 }];
        assert_eq!(
            ids(&c.nearby(&[1.0, 0.0], q, 40.5, &opts, &retrieved)),
            vec![0, 2, 3]
        );
        // Halfway round (path 20.5, at keyframe 20's place, which the 5 s window excludes):
        // keyframe 15 is 5 units away, its gate 0.55; nothing is proposed.
        let (c, opts) = lap(params.clone(), 20.5);
        let mid = c.nearby(&[1.0, 0.0], square(20.0), 20.5, &opts, &[]);
        assert!(mid.is_empty(), "{mid:?}");
        // The gate grows with the path: 4 units beside the start, one lap admits keyframe 0
        // only (keyframe 1 is 4.12 away, its gate 3.95); three laps (path 120) admit more, and
        // the nearest three are proposed.
        let (c, opts) = lap(params.clone(), 40.5);
        let beside = Vec3::new(0.0, -4.0, 0.0);
        assert_eq!(
            ids(&c.nearby(&[1.0, 0.0], beside, 40.5, &opts, &[])),
            vec![0]
        );
        assert_eq!(
            ids(&c.nearby(&[1.0, 0.0], beside, 120.0, &opts, &[])),
            vec![0, 1, 2]
        );
        // Off: no candidates, and a non-finite position proposes none.
        for p in [
            LoopCloserParams {
                nearby_candidates: 0,
                ..params.clone()
            },
            LoopCloserParams {
                nearby_drift: 0.0,
                ..params.clone()
            },
        ] {
            let (c, opts) = lap(p, 40.5);
            assert!(c.nearby(&[1.0, 0.0], q, 40.5, &opts, &[]).is_empty());
        }
        let (c, opts) = lap(params, 40.5);
        let nan = Vec3::new(f64::NAN, 0.0, 0.0);
        assert!(c.nearby(&[1.0, 0.0], nan, 40.5, &opts, &[]).is_empty());
    }
}
