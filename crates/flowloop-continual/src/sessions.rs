//! Multi-session data: per session, one image descriptor and one bird's-eye ground-truth position
//! per frame; and the labelled place dataset built from them (grid classes, embedded inputs).
//!
//! Sessions are cached in a directory as `NAME.desc.npy` (`frames x dim` `f32`),
//! `NAME.pos.npy` (`frames x 2` `f32`, metres) and one `sessions.json` holding the key that
//! produced them and the session list; a cache whose key differs from the requested one is
//! ignored (and overwritten).

use super::embedding::ClassProbabilityMap;
use super::{Batch, ContinualError, GridPartition};
use flowloop::formats::{read_npy_f32, write_npy_f32};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// One traversal: descriptors and ground-plane positions of its frames.
#[derive(Clone, Debug, PartialEq)]
pub struct Session {
    /// Unique name (also the cache file stem).
    pub name: String,
    /// Appearance condition (free text, for reports).
    pub condition: String,
    /// One descriptor per frame.
    pub descriptors: Batch,
    /// Bird's-eye position `(x, z)` of each frame, metres.
    pub positions: Vec<[f64; 2]>,
}

/// The sessions of an experiment (paper C section 5.1 item 2): one to train the embedding, one to
/// test, the rest for the robots' classifiers.
#[derive(Clone, Debug, PartialEq)]
pub struct SessionSet {
    /// Session of the generic embedding model.
    pub embedding: Session,
    /// Test session.
    pub test: Session,
    /// Sessions for student and teacher classifiers, in index order.
    pub train: Vec<Session>,
}

#[derive(Serialize, Deserialize)]
struct CacheIndex {
    key: String,
    embedding: SessionMeta,
    test: SessionMeta,
    train: Vec<SessionMeta>,
}

#[derive(Serialize, Deserialize)]
struct SessionMeta {
    name: String,
    condition: String,
}

impl Session {
    fn save(&self, dir: &Path) -> Result<SessionMeta, ContinualError> {
        let n = self.descriptors.rows();
        write_npy_f32(
            &dir.join(format!("{}.desc.npy", self.name)),
            &[n, self.descriptors.dim()],
            self.descriptors.as_slice(),
        )?;
        let pos: Vec<f32> = self
            .positions
            .iter()
            .flat_map(|p| [p[0] as f32, p[1] as f32])
            .collect();
        write_npy_f32(&dir.join(format!("{}.pos.npy", self.name)), &[n, 2], &pos)?;
        Ok(SessionMeta {
            name: self.name.clone(),
            condition: self.condition.clone(),
        })
    }

    fn load(dir: &Path, meta: &SessionMeta) -> Result<Self, ContinualError> {
        let dpath = dir.join(format!("{}.desc.npy", meta.name));
        let (dshape, d) = read_npy_f32(&dpath)?;
        let ppath = dir.join(format!("{}.pos.npy", meta.name));
        let (pshape, p) = read_npy_f32(&ppath)?;
        if dshape.len() != 2 || pshape != [dshape[0], 2] {
            return Err(ContinualError::Data(format!(
                "{} has shape {dshape:?} but {} has shape {pshape:?}",
                dpath.display(),
                ppath.display()
            )));
        }
        Ok(Self {
            name: meta.name.clone(),
            condition: meta.condition.clone(),
            descriptors: Batch::new(dshape[1].max(1), d)?,
            positions: p
                .chunks_exact(2)
                .map(|c| [f64::from(c[0]), f64::from(c[1])])
                .collect(),
        })
    }
}

impl SessionSet {
    /// Writes the set into `dir` (created if missing) under `key`.
    ///
    /// # Errors
    /// [`ContinualError::Io`] / [`ContinualError::Format`] on write failures.
    pub fn save(&self, dir: &Path, key: &str) -> Result<(), ContinualError> {
        std::fs::create_dir_all(dir).map_err(|source| ContinualError::Io {
            path: dir.to_path_buf(),
            source,
        })?;
        let index = CacheIndex {
            key: key.to_string(),
            embedding: self.embedding.save(dir)?,
            test: self.test.save(dir)?,
            train: self
                .train
                .iter()
                .map(|s| s.save(dir))
                .collect::<Result<_, _>>()?,
        };
        let path = dir.join("sessions.json");
        let text = serde_json::to_string_pretty(&index).map_err(|source| ContinualError::Json {
            path: path.clone(),
            source,
        })?;
        std::fs::write(&path, text).map_err(|source| ContinualError::Io { path, source })
    }

    /// Reads the set cached in `dir` if it was written under `key`; `Ok(None)` when there is no
    /// cache or its key differs.
    ///
    /// # Errors
    /// Malformed cache files ([`ContinualError::Json`], [`ContinualError::Format`]).
    pub fn load(dir: &Path, key: &str) -> Result<Option<Self>, ContinualError> {
        let path = dir.join("sessions.json");
        let Ok(text) = std::fs::read_to_string(&path) else {
            return Ok(None);
        };
        let index: CacheIndex =
            serde_json::from_str(&text).map_err(|source| ContinualError::Json {
                path: path.clone(),
                source,
            })?;
        if index.key != key {
            return Ok(None);
        }
        Ok(Some(Self {
            embedding: Session::load(dir, &index.embedding)?,
            test: Session::load(dir, &index.test)?,
            train: index
                .train
                .iter()
                .map(|m| Session::load(dir, m))
                .collect::<Result<_, _>>()?,
        }))
    }
}

/// A session turned into classifier inputs and place labels.
#[derive(Clone, Debug, PartialEq)]
pub struct LabelledSet {
    /// Session name.
    pub name: String,
    /// Appearance condition.
    pub condition: String,
    /// Classifier inputs (sparse RRF embeddings), one row per frame.
    pub inputs: Batch,
    /// Place class of each frame.
    pub labels: Vec<usize>,
}

impl LabelledSet {
    /// Frames per class (index = class) for `num_classes` classes.
    pub fn class_counts(&self, num_classes: usize) -> Vec<usize> {
        let mut n = vec![0; num_classes];
        for &c in &self.labels {
            if c < num_classes {
                n[c] += 1;
            }
        }
        n
    }

    /// The frames whose class is in `classes`: `(inputs, labels)`.
    pub fn restricted(&self, classes: &[usize]) -> (Batch, Vec<usize>) {
        let idx: Vec<usize> = (0..self.labels.len())
            .filter(|&i| classes.contains(&self.labels[i]))
            .collect();
        (
            self.inputs.select(&idx),
            idx.iter().map(|&i| self.labels[i]).collect(),
        )
    }
}

/// The labelled place dataset of an experiment.
#[derive(Clone, Debug)]
pub struct PlaceDataset {
    /// The place classes.
    pub grid: GridPartition,
    /// Robots' sessions.
    pub train: Vec<LabelledSet>,
    /// Test session.
    pub test: LabelledSet,
    /// Classes the embedding session visited.
    pub embedding_classes: Vec<usize>,
    /// Top-1 of the embedding model itself on the test session (the class its map ranks first):
    /// a reference for what the inputs carry, not a robot.
    pub embedding_top1: f64,
}

impl PlaceDataset {
    /// Labels every frame by a `cells x cells` grid over the bounding box of all sessions'
    /// positions, builds the embedding model from `set.embedding`, and embeds the test and train
    /// sessions as sparse `k`-hot RRFs.
    ///
    /// # Errors
    /// [`ContinualError::Data`] for empty sessions or positions; shape errors.
    pub fn build(set: &SessionSet, cells: usize, k: usize) -> Result<Self, ContinualError> {
        let all = std::iter::once(&set.embedding)
            .chain(std::iter::once(&set.test))
            .chain(set.train.iter());
        let grid = GridPartition::covering(all.flat_map(|s| s.positions.iter()), cells, cells)?;
        let label = |s: &Session| -> Result<Vec<usize>, ContinualError> {
            if s.positions.len() != s.descriptors.rows() {
                return Err(ContinualError::Data(format!(
                    "session {} has {} positions for {} descriptors",
                    s.name,
                    s.positions.len(),
                    s.descriptors.rows()
                )));
            }
            s.positions
                .iter()
                .map(|&p| {
                    grid.class_of(p).ok_or_else(|| {
                        ContinualError::Data(format!(
                            "session {}: position {p:?} outside the workspace",
                            s.name
                        ))
                    })
                })
                .collect()
        };
        let emb_labels = label(&set.embedding)?;
        let cpm = ClassProbabilityMap::new(
            &set.embedding.descriptors,
            &emb_labels,
            grid.num_classes(),
            k,
        )?;
        let make = |s: &Session| -> Result<LabelledSet, ContinualError> {
            Ok(LabelledSet {
                name: s.name.clone(),
                condition: s.condition.clone(),
                labels: label(s)?,
                inputs: cpm.embed(&s.descriptors)?,
            })
        };
        let test = make(&set.test)?;
        let hits = test
            .inputs
            .iter()
            .zip(&test.labels)
            .filter(|(x, c)| super::batch::argmax(x) == **c)
            .count();
        let embedding_top1 = hits as f64 / test.labels.len().max(1) as f64;
        Ok(Self {
            grid,
            test,
            train: set.train.iter().map(make).collect::<Result<_, _>>()?,
            embedding_classes: cpm.covered_classes(),
            embedding_top1,
        })
    }

    /// Number of place classes.
    pub fn num_classes(&self) -> usize {
        self.grid.num_classes()
    }

    /// Classifier input dimension.
    pub fn input_dim(&self) -> usize {
        self.test.inputs.dim()
    }
}
