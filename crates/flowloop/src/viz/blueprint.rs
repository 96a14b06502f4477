//! The review blueprint: which views a recording gets, and writing them as a Rerun blueprint.
//!
//! The layout is a tree of [`Layout`] nodes whose leaves are [`ViewSpec`]s. Each view lists the
//! entity paths it shows ([`ViewSpec::entities`], all from [`paths`]); its Rerun contents query
//! is exactly those paths (`+ /path`), so that the listing and the blueprint cannot disagree.
//! [`review_layout`] builds the tree for what a run has ([`RunContents`]): no flow view without
//! dense flow, no similarity view without descriptors, no ATE plot without ground truth, no loop
//! count without a loop closer, no loop edges, loop-score plot or event log without a loop, no
//! camera view without images.
//!
//! The Rust `rerun` 0.36.3 blueprint API has no view properties (plot legends, axis ranges, eye,
//! visual bounds, text-log columns), so the blueprint store is written here from Rerun's
//! blueprint archetypes, as the Python SDK writes it: `container/<uuid>`, `view/<uuid>`,
//! `view/<uuid>/ViewContents`, `view/<uuid>/<PropertyArchetype>`, `viewport` and the panels.

use super::{VizError, paths};
use rerun::external::re_log_types::{BlueprintActivationCommand, LogMsg};
use rerun::external::re_sdk_types::blueprint::archetypes as bpa;
use rerun::external::re_sdk_types::blueprint::components as bpc;
use rerun::external::re_sdk_types::blueprint::datatypes as bpd;
use rerun::external::re_sdk_types::datatypes as dt;
use rerun::{AsComponents, SerializedComponentBatch};

/// What a run records, which decides the views of [`review_layout`].
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct RunContents {
    /// Frames carry ground truth (the ATE plot, the ground-truth trajectories).
    pub ground_truth: bool,
    /// The odometry provides dense flow (`world/camera/image/flow`).
    pub dense_flow: bool,
    /// The loop closer exposes descriptors (`place/similarity`).
    pub descriptors: bool,
    /// There is a loop closer (the loop-count plot).
    pub loop_closer: bool,
    /// At least one loop was accepted (loop edges, the loop-score plot and the event log); a
    /// streaming recording assumes so when there is a loop closer.
    pub loops: bool,
    /// Verification rejected at least one retrieval candidate (the event log says why); a
    /// streaming recording assumes so when there is a loop closer.
    pub rejections: bool,
    /// Camera images are logged (the camera view).
    pub images: bool,
    /// The odometry lost the tracking on at least one frame (the event log says where).
    pub odometry_lost: bool,
}

/// Extents of the finished run, to frame the map and the 3-D view; `None` while streaming.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SceneBounds {
    /// Map coordinates (`map/*`): `[min_x, max_x]`, `[min_y, max_y]`.
    pub map: [[f64; 2]; 2],
    /// World coordinates of the trajectories: min and max corner.
    pub world: [[f64; 3]; 2],
    /// The world's up direction (unit).
    pub up: [f64; 3],
}

/// Rerun view classes used by the layout.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ViewClass {
    /// `3D`.
    Spatial3D,
    /// `2D`.
    Spatial2D,
    /// `TimeSeries`.
    TimeSeries,
    /// `Tensor`.
    Tensor,
    /// `TextLog`.
    TextLog,
}

impl ViewClass {
    /// Rerun's class identifier.
    pub fn identifier(self) -> &'static str {
        match self {
            Self::Spatial3D => "3D",
            Self::Spatial2D => "2D",
            Self::TimeSeries => "TimeSeries",
            Self::Tensor => "Tensor",
            Self::TextLog => "TextLog",
        }
    }
}

/// One view of the blueprint.
#[derive(Clone, Debug)]
pub struct ViewSpec {
    /// Title shown on the view's tab.
    pub name: &'static str,
    /// Kind of view.
    pub class: ViewClass,
    /// Space origin.
    pub origin: &'static str,
    /// The entity paths it shows (its contents query is `+ /path` for each).
    pub entities: Vec<&'static str>,
    properties: Vec<(&'static str, Vec<SerializedComponentBatch>)>,
}

impl ViewSpec {
    fn new(
        name: &'static str,
        class: ViewClass,
        origin: &'static str,
        entities: Vec<&'static str>,
    ) -> Self {
        Self {
            name,
            class,
            origin,
            entities,
            properties: Vec::new(),
        }
    }

    fn with_property(mut self, name: &'static str, archetype: &dyn AsComponents) -> Self {
        self.properties
            .push((name, archetype.as_serialized_batches()));
        self
    }

    /// The contents query expressions.
    pub fn contents(&self) -> Vec<String> {
        self.entities.iter().map(|e| format!("+ /{e}")).collect()
    }
}

/// A container or a view.
#[derive(Clone, Debug)]
pub enum Layout {
    /// Children left to right with column shares.
    Horizontal(Vec<Layout>, Vec<f32>),
    /// Children top to bottom with row shares.
    Vertical(Vec<Layout>, Vec<f32>),
    /// Children in a grid of this many columns.
    Grid(Vec<Layout>, u32),
    /// A view.
    View(Box<ViewSpec>),
}

impl Layout {
    /// Every view of the tree, depth first.
    pub fn views(&self) -> Vec<&ViewSpec> {
        match self {
            Self::View(v) => vec![v.as_ref()],
            Self::Horizontal(c, _) | Self::Vertical(c, _) | Self::Grid(c, _) => {
                c.iter().flat_map(Layout::views).collect()
            }
        }
    }
}

fn view(v: ViewSpec) -> Layout {
    Layout::View(Box::new(v))
}

/// Horizontal or vertical container; a single child stands alone.
fn split(vertical: bool, mut items: Vec<(Layout, f32)>) -> Layout {
    if items.len() == 1 {
        return items.remove(0).0;
    }
    let (children, shares) = items.into_iter().unzip();
    if vertical {
        Layout::Vertical(children, shares)
    } else {
        Layout::Horizontal(children, shares)
    }
}

fn plot(name: &'static str, entities: Vec<&'static str>, legend: bool) -> ViewSpec {
    ViewSpec::new(name, ViewClass::TimeSeries, "/", entities).with_property(
        "PlotLegend",
        &bpa::PlotLegend::new()
            .with_visible(legend)
            .with_corner(bpc::Corner2D::LeftTop),
    )
}

/// The review layout for a run with `contents` (see the [module docs](self)): the top-down map,
/// the 3-D world and the camera image (with the dense flow and the similarity matrix when the
/// run has them) on top; one plot per quantity and the event log below. `bounds` frames the map
/// and the 3-D view (a recording saved to a file knows them at the end).
pub fn review_layout(contents: &RunContents, bounds: Option<&SceneBounds>) -> Layout {
    let c = contents;
    let mut map_entities = vec![paths::MAP_ODOMETRY];
    if c.ground_truth {
        map_entities.push(paths::MAP_GROUND_TRUTH);
    }
    map_entities.extend([paths::MAP_ESTIMATED, paths::MAP_CAMERA]);
    if c.loops {
        map_entities.push(paths::MAP_LOOPS);
    }
    // The legend is placed from the route's extent, which a saved recording knows at the end.
    if bounds.is_some() {
        map_entities.push(paths::MAP_LEGEND);
    }
    let mut map = ViewSpec::new(
        "map (top-down)",
        ViewClass::Spatial2D,
        paths::MAP,
        map_entities,
    );
    if let Some(b) = bounds {
        let [x, y] = b.map;
        map = map.with_property(
            "VisualBounds2D",
            &bpa::VisualBounds2D::new(dt::Range2D {
                x_range: dt::Range1D([x[0], x[1]]),
                y_range: dt::Range1D([y[0], y[1]]),
            }),
        );
    }

    let mut world_entities = vec![paths::WORLD, paths::CAMERA];
    if c.images {
        world_entities.push(paths::IMAGE);
    }
    world_entities.push(paths::ODOMETRY);
    if c.ground_truth {
        world_entities.push(paths::GROUND_TRUTH);
    }
    // Keyframes and loop edges are left out: the reviewer adds them on demand.
    world_entities.push(paths::ESTIMATED);
    if c.loops {
        world_entities.push(paths::LOOPS);
    }
    let mut world = ViewSpec::new(
        "3-D world",
        ViewClass::Spatial3D,
        paths::WORLD,
        world_entities,
    );
    if let Some(b) = bounds {
        let [lo, hi] = b.world;
        let center: [f64; 3] = std::array::from_fn(|i| 0.5 * (lo[i] + hi[i]));
        let extent = (0..3).map(|i| hi[i] - lo[i]).fold(1.0, f64::max);
        // Above the route's centre and behind it (along a horizontal axis), so that the view
        // is oblique: about 50 degrees down.
        let back = if b.up[2].abs() < 0.9 {
            [0.0, 0.0, -1.0]
        } else {
            [0.0, -1.0, 0.0]
        };
        let eye: [f32; 3] =
            std::array::from_fn(|i| (center[i] + extent * (0.9 * b.up[i] + 0.7 * back[i])) as f32);
        world = world.with_property(
            "EyeControls3D",
            &bpa::EyeControls3D::new()
                .with_kind(bpc::Eye3DKind::Orbital)
                .with_position(rerun::Position3D::new(eye[0], eye[1], eye[2]))
                .with_look_target(rerun::Position3D::new(
                    center[0] as f32,
                    center[1] as f32,
                    center[2] as f32,
                ))
                .with_eye_up(rerun::Vector3D::from([
                    b.up[0] as f32,
                    b.up[1] as f32,
                    b.up[2] as f32,
                ])),
        );
    }

    let camera = ViewSpec::new(
        "camera + tracks",
        ViewClass::Spatial2D,
        paths::IMAGE,
        vec![paths::IMAGE, paths::TRACKS],
    );
    let mut images = Vec::new();
    if c.images {
        images.push((view(camera), 1.0));
    }
    if c.images && c.dense_flow {
        images.push((
            view(ViewSpec::new(
                "dense flow",
                ViewClass::Spatial2D,
                paths::IMAGE,
                vec![paths::FLOW],
            )),
            1.0,
        ));
    }
    let mut right = Vec::new();
    if !images.is_empty() {
        right.push((split(false, images), 1.0));
    }
    if c.descriptors {
        right.push((
            view(
                ViewSpec::new(
                    "keyframe similarity",
                    ViewClass::Tensor,
                    paths::SIMILARITY,
                    vec![paths::SIMILARITY],
                )
                .with_property(
                    "TensorScalarMapping",
                    &bpa::TensorScalarMapping::new()
                        .with_colormap(rerun::components::Colormap::Viridis),
                )
                .with_property(
                    "TensorViewFit",
                    &bpa::TensorViewFit::new().with_scaling(bpc::ViewFit::FillKeepAspectRatio),
                ),
            ),
            1.0,
        ));
    }
    let mut top = vec![(view(map), 0.40), (view(world), 0.30)];
    if !right.is_empty() {
        top.push((split(true, right), 0.30));
    }
    let top = split(false, top);

    let mut plots = Vec::new();
    if c.ground_truth {
        plots.push(plot("ATE so far (Sim3), m", vec![paths::ATE], false));
    }
    plots.push(plot(
        "ms per stage",
        vec![
            paths::ODOMETRY_MS,
            paths::PLACE_MS,
            paths::GRAPH_MS,
            paths::TOTAL_MS,
        ],
        true,
    ));
    plots.push(plot("odometry inliers", vec![paths::INLIERS], false));
    plots.push(plot("parallax, px", vec![paths::PARALLAX], false));
    plots.push(plot("keyframes", vec![paths::KEYFRAME_COUNT], false));
    if c.loop_closer {
        plots.push(plot("accepted loops", vec![paths::LOOP_COUNT], false));
    }
    if c.loop_closer && c.ground_truth {
        plots.push(plot(
            "loops vs ground truth",
            vec![paths::LOOP_PRECISION, paths::LOOP_RECALL],
            true,
        ));
    }
    if c.loops {
        plots.push(plot("loop score (cosine)", vec![paths::LOOP_SCORE], false));
    }
    let columns = if plots.len() > 4 {
        4
    } else {
        plots.len() as u32
    };
    let grid = Layout::Grid(plots.into_iter().map(view).collect(), columns);
    let mut bottom = vec![(grid, 0.66)];
    if c.loops || c.rejections || c.odometry_lost {
        let events = ViewSpec::new(
            "events: loops, rejections, graph optimisations, lost tracking",
            ViewClass::TextLog,
            paths::EVENTS,
            vec![paths::EVENTS],
        )
        .with_property(
            "TextLogColumns",
            &bpa::TextLogColumns::new()
                .with_timeline_columns([bpc::TimelineColumn(bpd::TimelineColumn {
                    visible: true.into(),
                    timeline: "frame".into(),
                })])
                .with_text_log_columns(
                    [
                        (bpd::TextLogColumnKind::EntityPath, false),
                        (bpd::TextLogColumnKind::LogLevel, false),
                        (bpd::TextLogColumnKind::Body, true),
                    ]
                    .map(|(kind, visible)| {
                        bpc::TextLogColumn(bpd::TextLogColumn {
                            visible: visible.into(),
                            kind,
                        })
                    }),
                ),
        );
        bottom.push((view(events), 0.34));
    }
    split(true, vec![(top, 0.60), (split(false, bottom), 0.40)])
}

/// Random version-4 UUID bytes and their text form.
fn new_uuid() -> ([u8; 16], String) {
    let mut b: [u8; 16] = rand::random();
    b[6] = (b[6] & 0x0f) | 0x40;
    b[8] = (b[8] & 0x3f) | 0x80;
    let h: String = b.iter().map(|x| format!("{x:02x}")).collect();
    let s = format!(
        "{}-{}-{}-{}-{}",
        &h[0..8],
        &h[8..12],
        &h[12..16],
        &h[16..20],
        &h[20..32]
    );
    (b, s)
}

/// Logs `node` to the blueprint stream; returns its blueprint path.
fn log_node(bp: &rerun::RecordingStream, node: &Layout) -> rerun::RecordingStreamResult<String> {
    let (kind, children, shares, grid) = match node {
        Layout::View(v) => {
            let path = format!("view/{}", new_uuid().1);
            bp.log(
                format!("{path}/ViewContents"),
                &bpa::ViewContents::new(
                    v.contents()
                        .into_iter()
                        .map(|q| bpc::QueryExpression(q.into())),
                ),
            )?;
            bp.log(
                path.as_str(),
                &bpa::ViewBlueprint::new(bpc::ViewClass(v.class.identifier().into()))
                    .with_display_name(v.name)
                    .with_space_origin(v.origin),
            )?;
            for (name, batches) in &v.properties {
                bp.log_serialized_batches(format!("{path}/{name}"), false, batches.clone())?;
            }
            return Ok(path);
        }
        Layout::Horizontal(c, s) => (bpc::ContainerKind::Horizontal, c, Some(s), None),
        Layout::Vertical(c, s) => (bpc::ContainerKind::Vertical, c, Some(s), None),
        Layout::Grid(c, n) => (bpc::ContainerKind::Grid, c, None, Some(*n)),
    };
    let child_paths = children
        .iter()
        .map(|c| log_node(bp, c))
        .collect::<Result<Vec<_>, _>>()?;
    let path = format!("container/{}", new_uuid().1);
    let mut arch = bpa::ContainerBlueprint::new(kind).with_contents(
        child_paths
            .iter()
            .map(|p| bpc::IncludedContent(p.as_str().into())),
    );
    match (kind, shares) {
        (bpc::ContainerKind::Horizontal, Some(s)) => {
            arch = arch.with_col_shares(s.iter().map(|&x| bpc::ColumnShare(x.into())));
        }
        (bpc::ContainerKind::Vertical, Some(s)) => {
            arch = arch.with_row_shares(s.iter().map(|&x| bpc::RowShare(x.into())));
        }
        _ => {}
    }
    if let Some(n) = grid {
        arch = arch.with_grid_columns(bpc::GridColumns(n.into()));
    }
    bp.log(path.as_str(), &arch)?;
    Ok(path)
}

/// The blueprint messages of `layout` for `application_id`: views, containers, the viewport
/// (no automatic views) and the panels (blueprint and selection panels collapsed, the time panel
/// following the newest data).
fn blueprint_messages(
    application_id: rerun::ApplicationId,
    layout: &Layout,
) -> rerun::RecordingStreamResult<Vec<LogMsg>> {
    let (bp, storage) = rerun::RecordingStreamBuilder::new(application_id)
        .recording_id(new_uuid().1)
        .blueprint()
        .memory()?;
    bp.set_time_sequence("blueprint", 0);
    // The root must be a container.
    let root = match layout {
        Layout::View(_) => Layout::Vertical(vec![layout.clone()], vec![1.0]),
        other => other.clone(),
    };
    let root_path = log_node(&bp, &root)?;
    let root_uuid = root_path.trim_start_matches("container/");
    let bytes = uuid_bytes(root_uuid);
    bp.log(
        "viewport",
        &bpa::ViewportBlueprint::new()
            .with_root_container(bpc::RootContainer(dt::Uuid { bytes }))
            .with_auto_layout(false)
            .with_auto_views(false),
    )?;
    bp.log(
        "blueprint_panel",
        &bpa::PanelBlueprint::new().with_state(bpc::PanelState::Collapsed),
    )?;
    bp.log(
        "selection_panel",
        &bpa::PanelBlueprint::new().with_state(bpc::PanelState::Collapsed),
    )?;
    bp.log(
        "time_panel",
        &bpa::TimePanelBlueprint::new()
            .with_state(bpc::PanelState::Collapsed)
            .with_timeline(bpc::TimelineName("frame".into()))
            .with_play_state(bpc::PlayState::Following),
    )?;
    // `take` flushes the stream first.
    Ok(storage.take())
}

/// The 16 bytes of a hyphenated UUID written by [`new_uuid`].
fn uuid_bytes(s: &str) -> [u8; 16] {
    let hex: Vec<u8> = s.bytes().filter(|b| *b != b'-').collect();
    let mut out = [0u8; 16];
    for (o, pair) in out.iter_mut().zip(hex.chunks(2)) {
        let digit = |c: u8| (c as char).to_digit(16).unwrap_or(0) as u8;
        *o = (digit(pair[0]) << 4) | digit(*pair.get(1).unwrap_or(&b'0'));
    }
    out
}

/// Sends `layout` as the active and default blueprint of `rec`'s application.
///
/// # Errors
/// [`VizError::Log`] if the blueprint cannot be serialised.
pub fn send_blueprint(rec: &rerun::RecordingStream, layout: &Layout) -> Result<(), VizError> {
    let fail = |e: rerun::RecordingStreamError| VizError::Log {
        entity: "blueprint".into(),
        message: e.to_string(),
    };
    let app = rec
        .store_info()
        .map(|i| i.application_id().clone())
        .unwrap_or_else(|| rerun::ApplicationId::from("flowloop"));
    let msgs = blueprint_messages(app, layout).map_err(fail)?;
    let Some(blueprint_id) = msgs.iter().find_map(|m| match m {
        LogMsg::SetStoreInfo(info) => Some(info.info.store_id.clone()),
        _ => None,
    }) else {
        return Err(VizError::Log {
            entity: "blueprint".into(),
            message: "no store info in the blueprint stream".into(),
        });
    };
    rec.send_blueprint(
        msgs,
        BlueprintActivationCommand {
            blueprint_id,
            make_active: true,
            make_default: true,
        },
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn all() -> RunContents {
        RunContents {
            ground_truth: true,
            dense_flow: true,
            descriptors: true,
            loop_closer: true,
            loops: true,
            rejections: true,
            images: true,
            odometry_lost: true,
        }
    }

    fn names(c: &RunContents) -> Vec<&'static str> {
        review_layout(c, None)
            .views()
            .iter()
            .map(|v| v.name)
            .collect()
    }

    #[test]
    fn views_follow_the_runs_contents() {
        let full = names(&all());
        assert_eq!(full.len(), 14, "{full:?}");
        assert!(full.contains(&"dense flow") && full.contains(&"keyframe similarity"));
        let bare = names(&RunContents::default());
        assert_eq!(
            bare,
            [
                "map (top-down)",
                "3-D world",
                "ms per stage",
                "odometry inliers",
                "parallax, px",
                "keyframes"
            ]
        );
        let geometric = names(&RunContents {
            dense_flow: false,
            ..all()
        });
        assert!(!geometric.contains(&"dense flow"));
        assert_eq!(geometric.len(), 13);
        // The loop precision / recall plot needs ground truth and a loop closer.
        let loop_plot = "loops vs ground truth";
        assert!(full.contains(&loop_plot));
        for c in [
            RunContents {
                ground_truth: false,
                ..all()
            },
            RunContents {
                loop_closer: false,
                ..all()
            },
        ] {
            assert!(!names(&c).contains(&loop_plot), "{c:?}");
        }
        // A lost frame alone brings the event log.
        let lost = names(&RunContents {
            odometry_lost: true,
            ..RunContents::default()
        });
        assert!(
            lost.contains(&"events: loops, rejections, graph optimisations, lost tracking"),
            "{lost:?}"
        );
    }

    #[test]
    fn every_view_shows_known_paths_and_every_path_but_the_on_demand_ones_has_a_view() {
        // A saved recording's layout knows the route's extent (and so shows the legend).
        let bounds = SceneBounds {
            map: [[-10.0, 10.0], [-5.0, 5.0]],
            world: [[-10.0, 0.0, -5.0], [10.0, 1.0, 5.0]],
            up: [0.0, -1.0, 0.0],
        };
        let streamed = review_layout(&all(), None);
        assert!(
            streamed
                .views()
                .iter()
                .all(|v| !v.entities.contains(&paths::MAP_LEGEND)),
            "a streamed recording has no legend"
        );
        let layout = review_layout(&all(), Some(&bounds));
        let mut shown: Vec<&str> = layout
            .views()
            .iter()
            .flat_map(|v| v.entities.clone())
            .collect();
        for p in &shown {
            assert!(paths::ALL.contains(p), "{p} is not in paths::ALL");
        }
        shown.sort_unstable();
        shown.dedup();
        let unshown: Vec<&&str> = paths::ALL
            .iter()
            .filter(|p| !shown.contains(p) && !paths::ON_DEMAND.contains(p))
            .collect();
        assert!(unshown.is_empty(), "paths without a view: {unshown:?}");
        for p in paths::ON_DEMAND {
            assert!(
                !shown.contains(&p),
                "{p} is on demand but in a default view"
            );
        }
    }

    #[test]
    fn uuids_round_trip() {
        let (b, s) = new_uuid();
        assert_eq!(s.len(), 36);
        assert_eq!(uuid_bytes(&s), b);
    }

    #[test]
    fn blueprint_serialises_with_bounds() {
        let bounds = SceneBounds {
            map: [[-10.0, 10.0], [-5.0, 5.0]],
            world: [[-10.0, 0.0, -5.0], [10.0, 1.0, 5.0]],
            up: [0.0, -1.0, 0.0],
        };
        let msgs = blueprint_messages(
            "flowloop_test".into(),
            &review_layout(&all(), Some(&bounds)),
        )
        .expect("blueprint");
        assert!(matches!(msgs.first(), Some(LogMsg::SetStoreInfo(_))));
        assert!(msgs.len() > 14, "{} messages", msgs.len());
    }
}
