//! Evaluation against evo 1.38.1, the KITTI devkit semantics and the TartanAir evaluator, on the
//! real fixtures in `../shared/data/trajectories`, plus every bad-input case.
//!
//! The evo numbers below are evo's own output, recorded as constants so that the tests need no
//! Python. Each case's `cmd` is the exact command (run in
//! `../shared/data/trajectories/evo-testdata` after `pip install evo==1.38.1`) that printed them; the
//! full-precision values were read from the results file, i.e. `cmd --save_results out.zip`, then
//! `stats.json` and the length of `error_array.npy` inside `out.zip`. The test parses `cmd` itself
//! into the flowloop configuration, so command and numbers cannot drift apart.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::{shared_data, tempdir};
use flowloop::eval::{
    self, Alignment, DeltaUnit, EvalConfig, EvalError, Metric, MetricResult, PoseFormat,
    PoseSeries, RpeOptions, RpeRelation, Stats, TartanOptions,
};
use flowloop::formats::{data_lines, parse_floats, read_kitti_poses};
use flowloop::geometry::{Quat, Se3, Vec3, na};
use std::fs;
use std::path::{Path, PathBuf};

const EVO_DIR: &str = "trajectories/evo-testdata";

/// One evo run and the statistics it reported.
struct EvoCase {
    cmd: &'static str,
    rmse: f64,
    mean: f64,
    median: f64,
    std: f64,
    min: f64,
    max: f64,
    sse: f64,
    pairs: usize,
}

/// The README table (first six rows) and more statistics and cases, all from evo 1.38.1.
const EVO_CASES: &[EvoCase] = &[
    EvoCase {
        cmd: "evo_ape kitti KITTI_00_gt.txt KITTI_00_ORB.txt -a",
        rmse: 1.303449714565045,
        mean: 1.1569971285389946,
        median: 1.0656247695558074,
        std: 0.6002822693968386,
        min: 0.06931322021483205,
        max: 3.587949120678975,
        sse: 7715.073440293025,
        pairs: 4541,
    },
    EvoCase {
        cmd: "evo_ape kitti KITTI_00_gt.txt KITTI_00_SPTAM.txt -a",
        rmse: 3.7384879075826025,
        mean: 3.4909766330848586,
        median: 3.642584641743261,
        std: 1.3376748418045574,
        min: 0.6947873474062781,
        max: 7.7689774065712776,
        sse: 63466.341223376854,
        pairs: 4541,
    },
    EvoCase {
        cmd: "evo_ape kitti KITTI_00_gt.txt KITTI_00_ORB.txt",
        rmse: 7.790288882656827,
        mean: 7.01175040166684,
        median: 6.801631674560281,
        std: 3.3946954473076767,
        min: 4.000000055511189e-09,
        max: 13.458508807381891,
        sse: 275586.9365744946,
        pairs: 4541,
    },
    EvoCase {
        cmd: "evo_ape kitti KITTI_00_gt.txt KITTI_00_ORB.txt --align_origin",
        rmse: 7.790305225236266,
        mean: 7.011764627814621,
        median: 6.801632551239153,
        std: 3.394703566803903,
        min: 4.040772169162999e-25,
        max: 13.458512711506364,
        sse: 275588.0928361417,
        pairs: 4541,
    },
    EvoCase {
        cmd: "evo_ape kitti KITTI_00_gt.txt KITTI_00_ORB.txt -as",
        rmse: 0.937709073611404,
        mean: 0.8726926319693136,
        median: 0.8446910134863976,
        std: 0.3430829008266512,
        min: 0.17951466687995615,
        max: 2.693499863613383,
        sse: 3992.8936108752687,
        pairs: 4541,
    },
    EvoCase {
        cmd: "evo_ape kitti KITTI_00_gt.txt KITTI_00_ORB.txt -s",
        rmse: 7.380185517359466,
        mean: 6.633520756181961,
        median: 6.349553443137063,
        std: 3.2347396569037055,
        min: 4.018792361321845e-09,
        max: 13.109253492904802,
        sse: 247335.2748869872,
        pairs: 4541,
    },
    EvoCase {
        cmd: "evo_ape tum freiburg1_xyz-groundtruth.txt freiburg1_xyz-rgbdslam.txt -a",
        rmse: 0.013470088849733695,
        mean: 0.012024498709110232,
        median: 0.011183186775061079,
        std: 0.006070809205890624,
        min: 0.0009550461813178077,
        max: 0.03475954589500904,
        sse: 0.14243298549148023,
        pairs: 785,
    },
    EvoCase {
        cmd: "evo_ape tum freiburg1_xyz-groundtruth.txt freiburg1_xyz-rgbdslam.txt",
        rmse: 0.020079418378506592,
        mean: 0.01806251843069654,
        median: 0.016517756173282168,
        std: 0.008770887660884508,
        min: 0.0012561023047507462,
        max: 0.04328943388403233,
        sse: 0.31649868829899996,
        pairs: 785,
    },
    EvoCase {
        cmd: "evo_ape tum freiburg1_xyz-groundtruth.txt freiburg1_xyz-rgbdslam.txt --align_origin",
        rmse: 0.0193679199417015,
        mean: 0.017348899180007264,
        median: 0.01586610065781946,
        std: 0.008609995360631843,
        min: 3.1401849173675503e-16,
        max: 0.04217667886684081,
        sse: 0.29446631345150454,
        pairs: 785,
    },
    EvoCase {
        cmd: "evo_ape tum fr2_desk_groundtruth.txt fr2_desk_ORB_kf_mono.txt -as",
        rmse: 0.007729264783424151,
        mean: 0.007103615951625692,
        median: 0.007099822211334254,
        std: 0.0030463378840978545,
        min: 0.0012163596984312152,
        max: 0.015688557595242313,
        sse: 0.007049501022889132,
        pairs: 118,
    },
    EvoCase {
        cmd: "evo_ape tum fr2_desk_groundtruth.txt fr2_desk_ORB_kf_mono.txt -s",
        rmse: 2.8918152547010796,
        mean: 2.731270292350811,
        median: 2.7086142523525467,
        std: 0.9501358099996997,
        min: 1.3318829920300923,
        max: 4.45298326520735,
        sse: 986.7862651439806,
        pairs: 118,
    },
    EvoCase {
        cmd: "evo_ape tum freiburg1_xyz-groundtruth.txt freiburg1_xyz-ORB_kf_mono.txt -as",
        rmse: 0.00975458189868511,
        mean: 0.008218698588816617,
        median: 0.007909070259951356,
        std: 0.005254032881924038,
        min: 0.001876848097027465,
        max: 0.027924001734076016,
        sse: 0.0030448597765809675,
        pairs: 32,
    },
    EvoCase {
        cmd: "evo_ape euroc V102_groundtruth.csv V102.txt -a",
        rmse: 0.09172711520685733,
        mean: 0.08152162194619834,
        median: 0.07791194901949527,
        std: 0.042048648247395404,
        min: 0.002619987097383053,
        max: 0.25581673381397085,
        sse: 6.714263204009318,
        pairs: 798,
    },
    EvoCase {
        cmd: "evo_ape euroc V102_groundtruth.csv V102.txt",
        rmse: 2.5541740462181335,
        mean: 2.5072878884642713,
        median: 2.377860678157887,
        std: 0.48714731112332615,
        min: 1.7521054261676152,
        max: 3.6551520318116726,
        sse: 5205.9964365827,
        pairs: 798,
    },
    EvoCase {
        cmd: "evo_rpe kitti KITTI_00_gt.txt KITTI_00_ORB.txt --delta 10 --delta_unit m",
        rmse: 0.23676346946465107,
        mean: 0.17230091749993448,
        median: 0.13848794835907108,
        std: 0.16238637350966226,
        min: 0.0253227196607831,
        max: 1.3313924766703351,
        sse: 19.844156927420322,
        pairs: 354,
    },
    EvoCase {
        cmd: "evo_rpe kitti KITTI_00_gt.txt KITTI_00_ORB.txt --delta 10 --delta_unit m --pairs_from_reference",
        rmse: 0.22809579353763287,
        mean: 0.1701098740271041,
        median: 0.13889900655777437,
        std: 0.1519549992203127,
        min: 0.02475046452982371,
        max: 1.381179746524745,
        sse: 18.57388569755379,
        pairs: 357,
    },
    EvoCase {
        cmd: "evo_rpe kitti KITTI_00_gt.txt KITTI_00_SPTAM.txt --delta 10 --delta_unit m",
        rmse: 0.28161332323878435,
        mean: 0.22526887542606264,
        median: 0.17834776833061325,
        std: 0.16899703426353113,
        min: 0.018752321055761478,
        max: 1.2065944255781624,
        sse: 28.23295872191077,
        pairs: 356,
    },
    EvoCase {
        cmd: "evo_rpe kitti KITTI_00_gt.txt KITTI_00_ORB.txt --delta 1 --delta_unit f",
        rmse: 0.028120377017393856,
        mean: 0.019301310981393958,
        median: 0.01470904343858892,
        std: 0.020450305572286533,
        min: 0.00031240026309761656,
        max: 0.30271249059536337,
        sse: 3.5900304403456915,
        pairs: 4540,
    },
    EvoCase {
        cmd: "evo_rpe kitti KITTI_00_gt.txt KITTI_00_ORB.txt --delta 100 --delta_unit f",
        rmse: 1.0532560766851646,
        mean: 0.9167621333951654,
        median: 0.8631900277256154,
        std: 0.5185513994262961,
        min: 0.22558738180564597,
        max: 2.9495345374304813,
        sse: 49.920676338340144,
        pairs: 45,
    },
    EvoCase {
        cmd: "evo_rpe kitti KITTI_00_gt.txt KITTI_00_ORB.txt --delta 10 --delta_unit f --all_pairs",
        rmse: 0.18934823038597612,
        mean: 0.13978226849548522,
        median: 0.11321949169175895,
        std: 0.12772497705835284,
        min: 0.004600557887213407,
        max: 1.5153832705472317,
        sse: 162.4488208992124,
        pairs: 4531,
    },
    EvoCase {
        cmd: "evo_rpe kitti KITTI_00_gt.txt KITTI_00_ORB.txt --delta 10 --delta_unit m --all_pairs",
        rmse: 0.23076404868596026,
        mean: 0.1723853980284087,
        median: 0.13571055541065577,
        std: 0.15341225737379446,
        min: 0.012510485837247906,
        max: 1.8920603317861557,
        sse: 241.391525270189,
        pairs: 4533,
    },
    EvoCase {
        cmd: "evo_rpe kitti KITTI_00_gt.txt KITTI_00_ORB.txt --delta 10 --delta_unit m -r angle_deg",
        rmse: 0.6542737378449711,
        mean: 0.23609006787320685,
        median: 0.0904365525603543,
        std: 0.6101930873791136,
        min: 0.007023203794067271,
        max: 6.20158418781979,
        sse: 151.538239907905,
        pairs: 354,
    },
    EvoCase {
        cmd: "evo_rpe kitti KITTI_00_gt.txt KITTI_00_ORB.txt --delta 10 --delta_unit m -r point_distance",
        rmse: 0.14763415499409688,
        mean: 0.09004207158732927,
        median: 0.061651906195515416,
        std: 0.1169968763048112,
        min: 5.506224829687767e-05,
        max: 1.2859170911683186,
        sse: 7.715728677170642,
        pairs: 354,
    },
    EvoCase {
        cmd: "evo_rpe tum freiburg1_xyz-groundtruth.txt freiburg1_xyz-rgbdslam.txt",
        rmse: 0.0057643708489283196,
        mean: 0.004815609470203964,
        median: 0.004138857799364448,
        std: 0.0031682608343468967,
        min: 0.00017106115346223795,
        max: 0.020865814532329833,
        sse: 0.02605072948663608,
        pairs: 784,
    },
    EvoCase {
        cmd: "evo_rpe tum freiburg1_xyz-groundtruth.txt freiburg1_xyz-rgbdslam.txt --delta 1 --delta_unit m",
        rmse: 0.02256257958901984,
        mean: 0.021965234805441988,
        median: 0.021461608847760896,
        std: 0.0051573692569617784,
        min: 0.016098274054641988,
        max: 0.032010210063776454,
        sse: 0.004072559981686837,
        pairs: 8,
    },
    EvoCase {
        cmd: "evo_rpe tum fr2_desk_groundtruth.txt fr2_desk_ORB_kf_mono.txt -as --delta 1 --delta_unit m",
        rmse: 0.01977148144154491,
        mean: 0.017609495344117907,
        median: 0.01507749344659033,
        std: 0.008989836045159261,
        min: 0.009101027058014301,
        max: 0.04338041165431191,
        sse: 0.004690937740720257,
        pairs: 12,
    },
    EvoCase {
        cmd: "evo_rpe tum fr2_desk_groundtruth.txt fr2_desk_ORB_kf_mono.txt -s --delta 5 --delta_unit f",
        rmse: 0.012600407708729056,
        mean: 0.01096489410820514,
        median: 0.00994450336586158,
        std: 0.006208169748166264,
        min: 0.004103076100889521,
        max: 0.03220102408818574,
        sse: 0.0036517163118025674,
        pairs: 23,
    },
    EvoCase {
        cmd: "evo_rpe euroc V102_groundtruth.csv V102.txt --delta 1 --delta_unit m",
        rmse: 0.06028386608269807,
        mean: 0.04742567235572755,
        median: 0.03577282470018171,
        std: 0.03721491786211349,
        min: 0.009379413105332558,
        max: 0.245869569989185,
        sse: 0.26165840471112056,
        pairs: 72,
    },
    EvoCase {
        cmd: "evo_rpe euroc V102_groundtruth.csv V102.txt --delta 1 --delta_unit m -r angle_deg",
        rmse: 1.566417332138407,
        mean: 0.635210074957958,
        median: 0.23099299661017336,
        std: 1.4318419672210718,
        min: 0.020229815347843755,
        max: 9.716721047162837,
        sse: 176.6637546064995,
        pairs: 72,
    },
];

/// Parses an `evo_ape`/`evo_rpe` command line into flowloop's inputs and configuration.
fn config_from_evo(cmd: &str) -> (PathBuf, PoseFormat, PathBuf, PoseFormat, EvalConfig) {
    let t: Vec<&str> = cmd.split_whitespace().collect();
    let metric = match t[0] {
        "evo_ape" => Metric::Ape,
        "evo_rpe" => Metric::Rpe,
        other => panic!("unknown tool {other}"),
    };
    let (gt_fmt, est_fmt) = match t[1] {
        "kitti" => (PoseFormat::Kitti, PoseFormat::Kitti),
        "tum" => (PoseFormat::Tum, PoseFormat::Tum),
        "euroc" => (PoseFormat::Euroc, PoseFormat::Tum),
        other => panic!("unknown mode {other}"),
    };
    let dir = shared_data(EVO_DIR);
    let mut cfg = EvalConfig {
        metric,
        ..EvalConfig::default()
    };
    let mut rpe = RpeOptions::default();
    let mut k = 4;
    while k < t.len() {
        match t[k] {
            "-a" => cfg.alignment = Alignment::Se3,
            "-as" => cfg.alignment = Alignment::Sim3,
            "-s" => cfg.alignment = Alignment::Scale,
            "--align_origin" => cfg.alignment = Alignment::Origin,
            "--all_pairs" => rpe.all_pairs = true,
            "--pairs_from_reference" => rpe.pairs_from_reference = true,
            "--delta" => {
                k += 1;
                rpe.delta = t[k].parse().unwrap();
            }
            "--delta_unit" => {
                k += 1;
                rpe.unit = match t[k] {
                    "f" => DeltaUnit::Frames,
                    "m" => DeltaUnit::Meters,
                    u => panic!("unit {u}"),
                };
            }
            "-r" => {
                k += 1;
                rpe.relation = t[k].parse().unwrap();
            }
            other => panic!("unhandled evo flag {other}"),
        }
        k += 1;
    }
    cfg.rpe = rpe;
    (dir.join(t[2]), gt_fmt, dir.join(t[3]), est_fmt, cfg)
}

fn run(cmd: &str) -> eval::Evaluation {
    let (gt, gf, est, ef, cfg) = config_from_evo(cmd);
    eval::evaluate_files(&gt, Some(gf), &est, Some(ef), &cfg)
        .unwrap_or_else(|e| panic!("{cmd}: {e}"))
}

fn stats_of(e: &eval::Evaluation) -> &Stats {
    match &e.result {
        MetricResult::Errors(s) => &s.stats,
        other => panic!("not an error series: {other:?}"),
    }
}

/// `|ours − evo| <= 1e-5 |evo| + 1e-12`: relative agreement to 1e-5, with an absolute floor for
/// minima that are pure rounding noise (evo prints 4e-25 m for a pose that coincides exactly).
fn agrees(ours: f64, evo: f64) -> bool {
    (ours - evo).abs() <= 1e-5 * evo.abs() + 1e-12
}

#[test]
fn every_evo_statistic_is_reproduced_to_1e5_with_the_same_pairs() {
    let mut worst: (f64, &str, &str) = (0.0, "", "");
    for case in EVO_CASES {
        let e = run(case.cmd);
        let s = stats_of(&e);
        assert_eq!(s.pairs, case.pairs, "{}: number of pairs", case.cmd);
        for (name, ours, evo) in [
            ("rmse", s.rmse, case.rmse),
            ("mean", s.mean, case.mean),
            ("median", s.median, case.median),
            ("std", s.std, case.std),
            ("min", s.min, case.min),
            ("max", s.max, case.max),
            ("sse", s.sse, case.sse),
        ] {
            assert!(
                agrees(ours, evo),
                "{}: {name} = {ours:.12e}, evo {evo:.12e} (relative {:.2e})",
                case.cmd,
                (ours - evo).abs() / evo.abs()
            );
            if evo.abs() > 1e-6 {
                let rel = (ours - evo).abs() / evo.abs();
                if rel > worst.0 {
                    worst = (rel, case.cmd, name);
                }
            }
        }
    }
    println!(
        "worst relative deviation from evo: {:.2e} ({}: {})",
        worst.0, worst.1, worst.2
    );
}

#[test]
fn readme_table_rows_are_reproduced() {
    // The six rows of ../shared/data/README.md, at the printed precision (6 decimals).
    let rows = [
        (
            "evo_ape kitti KITTI_00_gt.txt KITTI_00_ORB.txt -a",
            4541,
            1.303450,
        ),
        (
            "evo_ape kitti KITTI_00_gt.txt KITTI_00_SPTAM.txt -a",
            4541,
            3.738488,
        ),
        (
            "evo_rpe kitti KITTI_00_gt.txt KITTI_00_ORB.txt --delta 10 --delta_unit m",
            354,
            0.236763,
        ),
        (
            "evo_ape tum freiburg1_xyz-groundtruth.txt freiburg1_xyz-rgbdslam.txt -a",
            785,
            0.013470,
        ),
        (
            "evo_ape tum fr2_desk_groundtruth.txt fr2_desk_ORB_kf_mono.txt -as",
            118,
            0.007729,
        ),
        (
            "evo_ape euroc V102_groundtruth.csv V102.txt -a",
            798,
            0.091727,
        ),
    ];
    for (cmd, pairs, rmse) in rows {
        let e = run(cmd);
        let s = stats_of(&e);
        assert_eq!(s.pairs, pairs, "{cmd}");
        assert!(
            (s.rmse - rmse).abs() <= 5e-7,
            "{cmd}: rmse {} vs {rmse}",
            s.rmse
        );
    }
    // The Sim(3) scale of the fr2_desk row: 2.228021753589329 per the README.
    let e = run("evo_ape tum fr2_desk_groundtruth.txt fr2_desk_ORB_kf_mono.txt -as");
    assert!(
        agrees(e.alignment.scale, 2.228021753589329),
        "scale {}",
        e.alignment.scale
    );
}

/// Statistics stored by a 2018 evo in `res_files/*.zip` (read from each zip's `stats.json` and
/// `error_array.npz`).
struct Stored {
    file: &'static str,
    cmd: &'static str,
    rmse: f64,
    mean: f64,
    median: f64,
    std: f64,
    min: f64,
    max: f64,
    sse: f64,
    pairs: usize,
}

const STORED: &[Stored] = &[
    Stored {
        file: "orb_ape.zip",
        cmd: "evo_ape kitti KITTI_00_gt.txt KITTI_00_ORB.txt -a",
        rmse: 1.3034497145650266,
        mean: 1.1569971285389768,
        median: 1.065624769555848,
        std: 0.6002822693968323,
        min: 0.06931322021483087,
        max: 3.587949120678954,
        sse: 7715.073440292808,
        pairs: 4541,
    },
    Stored {
        file: "sptam_ape.zip",
        cmd: "evo_ape kitti KITTI_00_gt.txt KITTI_00_SPTAM.txt -a",
        rmse: 3.738487907582613,
        mean: 3.4909766330848684,
        median: 3.6425846417432637,
        std: 1.3376748418045645,
        min: 0.694787347406252,
        max: 7.7689774065713175,
        sse: 63466.34122337722,
        pairs: 4541,
    },
    Stored {
        file: "orb_rpe.zip",
        cmd: "evo_rpe kitti KITTI_00_gt.txt KITTI_00_ORB.txt --delta 10 --delta_unit m",
        rmse: 0.22626134329310163,
        mean: 0.16901737200653275,
        median: 0.13848432516645606,
        std: 0.1504238127053164,
        min: 0.025322719660754993,
        max: 1.2722090778658726,
        sse: 18.07155100048597,
        pairs: 353,
    },
    Stored {
        file: "sptam_rpe.zip",
        cmd: "evo_rpe kitti KITTI_00_gt.txt KITTI_00_SPTAM.txt --delta 10 --delta_unit m",
        rmse: 0.27607109043606004,
        mean: 0.22284797909537604,
        median: 0.1783338691210611,
        std: 0.16295405851853487,
        min: 0.01875232105572263,
        max: 1.2065944255781629,
        sse: 27.05641267596711,
        pairs: 355,
    },
];

#[test]
fn stored_evo_result_files_are_reproduced() {
    assert!(shared_data(EVO_DIR).join("res_files").is_dir());
    for st in STORED {
        let e = run(st.cmd);
        let errors = match &e.result {
            MetricResult::Errors(s) => &s.errors,
            _ => unreachable!(),
        };
        // evo 1.38.1 starts the metre-based pair chain at pose 0; the 2018 evo that wrote the RPE
        // zips started it at the first pose 10 m along, so it has exactly one pair less: the
        // first. (Its APE zips equal today's evo.)
        let skip = errors.len() - st.pairs;
        assert!(
            skip <= 1,
            "{}: {} pairs vs stored {}",
            st.file,
            errors.len(),
            st.pairs
        );
        let s = Stats::from_errors(&errors[skip..]).unwrap();
        assert_eq!(s.pairs, st.pairs);
        for (name, ours, evo) in [
            ("rmse", s.rmse, st.rmse),
            ("mean", s.mean, st.mean),
            ("median", s.median, st.median),
            ("std", s.std, st.std),
            ("min", s.min, st.min),
            ("max", s.max, st.max),
            ("sse", s.sse, st.sse),
        ] {
            assert!(
                agrees(ours, evo),
                "{}: {name} {ours} vs stored {evo}",
                st.file
            );
        }
    }
}

#[test]
fn rpe_angle_uses_the_same_pairs_as_translation() {
    let t = run("evo_rpe kitti KITTI_00_gt.txt KITTI_00_ORB.txt --delta 10 --delta_unit m");
    let a = run(
        "evo_rpe kitti KITTI_00_gt.txt KITTI_00_ORB.txt --delta 10 --delta_unit m -r angle_deg",
    );
    let ids = |e: &eval::Evaluation| match &e.result {
        MetricResult::Errors(s) => s.ids.clone(),
        _ => unreachable!(),
    };
    assert_eq!(ids(&t), ids(&a));
}

// ---------------------------------------------------------------------------------------------
// KITTI segment drift

/// The devkit's `calcSequenceErrors`, written out the plain way: `Se3` poses (re-orthonormalised
/// by the KITTI reader), a linear scan for the last frame, `Se3::angle` for the rotation error.
fn naive_kitti_drift(gt: &[Se3], est: &[Se3]) -> (f64, f64, usize) {
    let mut dist = vec![0.0];
    for i in 1..gt.len() {
        dist.push(dist[i - 1] + (gt[i].translation - gt[i - 1].translation).norm());
    }
    let (mut t_sum, mut r_sum, mut n) = (0.0, 0.0, 0usize);
    for first in (0..gt.len()).step_by(10) {
        for len in [100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0] {
            let Some(last) = (first..gt.len()).find(|&i| dist[i] > dist[first] + len) else {
                continue;
            };
            let delta_gt = gt[first].inverse() * gt[last];
            let delta_est = est[first].inverse() * est[last];
            let err = delta_est.inverse() * delta_gt;
            t_sum += err.translation.norm() / len;
            r_sum += err.angle() / len;
            n += 1;
        }
    }
    let n_f = n as f64;
    (100.0 * t_sum / n_f, 100.0 * (r_sum / n_f).to_degrees(), n)
}

#[test]
fn kitti_drift_of_orb_on_00_matches_a_straightforward_computation() {
    let dir = shared_data(EVO_DIR);
    let (gt_path, est_path) = (dir.join("KITTI_00_gt.txt"), dir.join("KITTI_00_ORB.txt"));
    let cfg = EvalConfig {
        metric: Metric::Kitti,
        ..EvalConfig::default()
    };
    let e = eval::evaluate_files(&gt_path, None, &est_path, None, &cfg).unwrap();
    let MetricResult::Drift(d) = &e.result else {
        panic!("not a drift result")
    };
    let gt = read_kitti_poses(&gt_path).unwrap();
    let est = read_kitti_poses(&est_path).unwrap();
    let (t_rel, r_rel, n) = naive_kitti_drift(&gt, &est);
    println!(
        "KITTI 00 ORB drift: t_rel {:.9} % (naive {t_rel:.9}), r_rel {:.9} deg/100m (naive {r_rel:.9}), {} segments",
        d.t_rel_percent, d.r_rel_deg_per_100m, d.segments
    );
    assert_eq!(d.segments, n);
    assert_eq!(d.segments, 3283);
    assert!(
        (d.t_rel_percent - t_rel).abs() <= 1e-6 * t_rel,
        "t_rel {} vs {t_rel}",
        d.t_rel_percent
    );
    assert!(
        (d.r_rel_deg_per_100m - r_rel).abs() <= 1e-5 * r_rel,
        "r_rel {} vs {r_rel}",
        d.r_rel_deg_per_100m
    );
    // ORB-SLAM2 stereo's published KITTI 00 figures are 0.70 % and 0.25 deg/100 m.
    assert!((d.t_rel_percent - 0.70).abs() < 0.005);
    assert!((d.r_rel_deg_per_100m - 0.25).abs() < 0.005);
    let per_len: usize = d.per_length.iter().map(|l| l.segments).sum();
    assert_eq!(per_len, d.segments);
    assert_eq!(d.per_length[0].segments, 445);
}

// ---------------------------------------------------------------------------------------------
// TartanAir evaluator

/// Numbers from a line-by-line re-implementation of castacks/tartanair_tools `evaluation/`
/// (`TartanAirEvaluator.evaluate_one_trajectory`, numpy 2.4 / scipy 1.17) on the same inputs; KITTI
/// poses were fed to it as `tx ty tz qx qy qz qw` with the quaternion from scipy's
/// `Rotation.from_matrix` of each 3x3 block.
struct TartanRef {
    ate: f64,
    ate_scale: f64,
    scale: f64,
    rpe_rot: Option<f64>,
    rpe_trans: Option<f64>,
    kitti_r_deg_per_m: Option<f64>,
    kitti_t: Option<f64>,
}

fn check_tartan(ours: &eval::TartanScore, r: &TartanRef, tol: f64, what: &str) {
    let close = |a: f64, b: f64| (a - b).abs() <= tol * b.abs();
    assert!(
        close(ours.ate, r.ate),
        "{what}: ate {} vs {}",
        ours.ate,
        r.ate
    );
    assert!(
        close(ours.ate_scale, r.ate_scale),
        "{what}: ate_scale {} vs {}",
        ours.ate_scale,
        r.ate_scale
    );
    assert!(
        close(ours.scale, r.scale),
        "{what}: scale {} vs {}",
        ours.scale,
        r.scale
    );
    if let Some(v) = r.rpe_rot {
        assert!(
            close(ours.rpe_rot_rad, v),
            "{what}: rpe_rot {} vs {v}",
            ours.rpe_rot_rad
        );
    }
    if let Some(v) = r.rpe_trans {
        assert!(
            close(ours.rpe_trans, v),
            "{what}: rpe_trans {} vs {v}",
            ours.rpe_trans
        );
    }
    match (ours.kitti_r_rel_deg_per_m, r.kitti_r_deg_per_m) {
        (Some(a), Some(b)) => assert!(close(a, b), "{what}: kitti r {a} vs {b}"),
        (None, None) => {}
        (a, b) => panic!("{what}: kitti r {a:?} vs {b:?}"),
    }
    match (ours.kitti_t_rel, r.kitti_t) {
        (Some(a), Some(b)) => assert!(close(a, b), "{what}: kitti t {a} vs {b}"),
        (None, None) => {}
        (a, b) => panic!("{what}: kitti t {a:?} vs {b:?}"),
    }
}

fn kitti_series(name: &str, n: usize) -> PoseSeries {
    let p = shared_data(EVO_DIR).join(name);
    let s = eval::read_poses(&p, PoseFormat::Kitti).unwrap();
    s.select(&(0..n.min(s.len())).collect::<Vec<_>>()).unwrap()
}

#[test]
fn tartanair_evaluator_on_kitti_prefix_matches_the_reference() {
    let gt = kitti_series("KITTI_00_gt.txt", 99);
    let est = kitti_series("KITTI_00_ORB.txt", 99);
    // 99 poses < sqrt(10000): every ordered pair, deterministic.
    let mono = eval::tartanair(&gt, &est, &TartanOptions::default()).unwrap();
    assert_eq!(mono.rpe_pairs, 99 * 99);
    check_tartan(
        &mono,
        &TartanRef {
            ate: 0.2037437986905233,
            ate_scale: 1.0168008103187307,
            scale: 1.023359324843673,
            rpe_rot: Some(0.005942645673610333),
            rpe_trans: Some(0.5701646410659253),
            kitti_r_deg_per_m: Some(0.016617669470427327),
            kitti_t: Some(0.022410099957234683),
        },
        1e-5,
        "first 99, scale",
    );
    let stereo = eval::tartanair(
        &gt,
        &est,
        &TartanOptions {
            scale: false,
            ..TartanOptions::default()
        },
    )
    .unwrap();
    check_tartan(
        &stereo,
        &TartanRef {
            ate: 0.4734507907009727,
            ate_scale: 1.0,
            scale: 1.0,
            rpe_rot: Some(0.005942645673610333),
            rpe_trans: Some(0.6806629327758085),
            kitti_r_deg_per_m: Some(0.016617669470427327),
            kitti_t: Some(0.025314711367443118),
        },
        1e-5,
        "first 99, no scale",
    );
}

#[test]
fn tartanair_evaluator_on_full_kitti_00_matches_the_reference() {
    let gt = kitti_series("KITTI_00_gt.txt", usize::MAX);
    let est = kitti_series("KITTI_00_ORB.txt", usize::MAX);
    // RPE samples 10,000 random pairs here (as the reference does with Python's `random`), so only
    // the deterministic parts are compared.
    let mono = eval::tartanair(&gt, &est, &TartanOptions::default()).unwrap();
    assert_eq!(mono.rpe_pairs, 10_000);
    check_tartan(
        &mono,
        &TartanRef {
            ate: 0.9377200711370065,
            ate_scale: 1.00472164294662,
            scale: 1.0043638311508505,
            rpe_rot: None,
            rpe_trans: None,
            kitti_r_deg_per_m: Some(0.020167480923606658),
            kitti_t: Some(0.014596596536722727),
        },
        1e-5,
        "full, scale",
    );
    let kitti_type = eval::tartanair(
        &gt,
        &est,
        &TartanOptions {
            scale: false,
            kittitype: true,
            ..TartanOptions::default()
        },
    )
    .unwrap();
    check_tartan(
        &kitti_type,
        &TartanRef {
            // Without scale the TartanAir ATE is evo's SE(3)-aligned APE rmse (1.303450).
            ate: 1.3034497145650226,
            ate_scale: 1.0,
            scale: 1.0,
            rpe_rot: None,
            rpe_trans: None,
            kitti_r_deg_per_m: Some(0.0024867660925117483),
            kitti_t: Some(0.0069578212400027905),
        },
        1e-5,
        "full, kittitype",
    );
}

/// The synthetic estimate of the TartanAir sample: `p' = 0.5 Rz(0.3) p + i (0.02, −0.01, 0.005)`,
/// `q' = exp(0.004 i a) Rz(0.3) q` with `a = (0.2, 0.5, 0.8)/‖·‖`, on the raw NED poses.
fn tartan_sample_pair() -> (PoseSeries, PoseSeries) {
    let path = shared_data("tartanair/sample-first60/pose_left.txt");
    let rz = Quat::from_scaled_axis(Vec3::new(0.0, 0.0, 0.3));
    let axis = Vec3::new(0.2, 0.5, 0.8).normalize();
    let (mut gt, mut est) = (Vec::new(), Vec::new());
    for (i, (n, line)) in data_lines(&path).unwrap().iter().enumerate() {
        let v = parse_floats(&path, *n, line, Some(7)).unwrap();
        let q = Quat::from_quaternion(na::Quaternion::new(v[6], v[3], v[4], v[5]));
        let p = Vec3::new(v[0], v[1], v[2]);
        let k = i as f64;
        gt.push(Se3::new(q, p));
        est.push(Se3::new(
            Quat::from_scaled_axis(axis * (0.004 * k)) * rz * q,
            rz * p * 0.5 + Vec3::new(0.02, -0.01, 0.005) * k,
        ));
    }
    (
        PoseSeries::from_poses(&gt, None),
        PoseSeries::from_poses(&est, None),
    )
}

#[test]
fn tartanair_evaluator_on_the_tartanair_sample_matches_the_reference() {
    let (gt, est) = tartan_sample_pair();
    assert_eq!(gt.len(), 60);
    let s = eval::tartanair(&gt, &est, &TartanOptions::default()).unwrap();
    assert_eq!(s.rpe_pairs, 3600);
    // The sample travels 3.5 m, less than the shortest segment (5 m): the reference's drift is NaN.
    check_tartan(
        &s,
        &TartanRef {
            ate: 0.1895042385523976,
            ate_scale: 2.429672376430954,
            scale: 0.8331411434249848,
            rpe_rot: Some(0.07997777781875356),
            rpe_trans: Some(0.9578301189411024),
            kitti_r_deg_per_m: None,
            kitti_t: None,
        },
        // The reference's acos gives ~1.5e-8 rad instead of 0 on the 60 i = j pairs.
        1e-8,
        "tartanair sample",
    );
}

// ---------------------------------------------------------------------------------------------
// Bad input

fn write(dir: &Path, name: &str, text: &str) -> PathBuf {
    let p = dir.join(name);
    fs::write(&p, text).unwrap();
    p
}

const KITTI_ID: &str = "1 0 0 0 0 1 0 0 0 0 1 0";

fn err_text(r: Result<eval::Evaluation, EvalError>) -> String {
    match r {
        Ok(_) => panic!("expected an error"),
        Err(e) => e.to_string(),
    }
}

fn eval_files(
    gt: &Path,
    gf: PoseFormat,
    est: &Path,
    ef: PoseFormat,
) -> Result<eval::Evaluation, EvalError> {
    eval::evaluate_files(gt, Some(gf), est, Some(ef), &EvalConfig::default())
}

#[test]
fn bad_input_names_file_and_line() {
    let dir = tempdir();
    let d = dir.path();
    let good = write(
        d,
        "good.txt",
        &format!("{KITTI_ID}\n{KITTI_ID}\n{KITTI_ID}\n"),
    );
    let k = PoseFormat::Kitti;

    let ragged = write(
        d,
        "ragged.txt",
        &format!("{KITTI_ID}\n1 0 0 0 0 1 0 0 0 0 1\n{KITTI_ID}\n"),
    );
    let msg = err_text(eval_files(&good, k, &ragged, k));
    assert!(
        msg.contains("ragged.txt:2:") && msg.contains("expected 12 numbers, found 11"),
        "{msg}"
    );

    let nan = write(
        d,
        "nan.txt",
        &format!("{KITTI_ID}\n{KITTI_ID}\n1 0 0 NaN 0 1 0 0 0 0 1 0\n"),
    );
    let msg = err_text(eval_files(&good, k, &nan, k));
    assert!(
        msg.contains("nan.txt:3:") && msg.contains("non-finite"),
        "{msg}"
    );

    let skew = write(
        d,
        "skew.txt",
        &format!("# header\n{KITTI_ID}\n1 0.1 0 0 0 1 0 0 0 0 1 0\n"),
    );
    let msg = err_text(eval_files(&good, k, &skew, k));
    assert!(
        msg.contains("skew.txt:3:") && msg.contains("not orthonormal"),
        "{msg}"
    );

    let empty = write(d, "empty.txt", "# nothing here\n\n");
    let msg = err_text(eval_files(&empty, k, &good, k));
    assert!(
        msg.contains("empty.txt") && msg.contains("no poses"),
        "{msg}"
    );

    // Mismatched lengths without timestamps: the longer file's first unpaired line.
    let longer = write(
        d,
        "longer.txt",
        &format!("{KITTI_ID}\n\n{KITTI_ID}\n{KITTI_ID}\n{KITTI_ID}\n"),
    );
    let msg = err_text(eval_files(&good, k, &longer, k));
    assert!(
        msg.contains("longer.txt:5:") && msg.contains("pose 4 has no counterpart"),
        "{msg}"
    );
    let msg = err_text(eval_files(&longer, k, &good, k));
    assert!(msg.contains("longer.txt:5:"), "{msg}");

    // TUM: a quaternion that is not unit, a NaN, and stamps that match nothing.
    let tum_a = write(
        d,
        "a.tum",
        "0.0 0 0 0 0 0 0 1\n0.1 1 0 0 0 0 0 1\n0.2 2 0 0 0 0 0 1\n",
    );
    let tum_q = write(d, "q.tum", "0.0 0 0 0 0 0 0 1\n0.1 1 0 0 0 0 0 2\n");
    let msg = err_text(eval_files(&tum_a, PoseFormat::Tum, &tum_q, PoseFormat::Tum));
    assert!(
        msg.contains("q.tum:2:") && msg.contains("quaternion"),
        "{msg}"
    );
    let tum_nan = write(d, "n.tum", "0.0 0 0 0 0 0 0 1\n0.1 nan 0 0 0 0 0 1\n");
    let msg = err_text(eval_files(
        &tum_a,
        PoseFormat::Tum,
        &tum_nan,
        PoseFormat::Tum,
    ));
    assert!(
        msg.contains("n.tum:2:") && msg.contains("non-finite"),
        "{msg}"
    );
    let tum_late = write(d, "late.tum", "5.0 0 0 0 0 0 0 1\n6.0 1 0 0 0 0 0 1\n");
    let msg = err_text(eval_files(
        &tum_a,
        PoseFormat::Tum,
        &tum_late,
        PoseFormat::Tum,
    ));
    assert!(
        msg.contains("a.tum") && msg.contains("late.tum") && msg.contains("0.01 s"),
        "{msg}"
    );

    // EuRoC: a ragged line after the header.
    let csv = write(
        d,
        "gt.csv",
        "#timestamp, x, y, z, qw, qx, qy, qz\n1000000000,0,0,0,1,0,0,0\n1100000000,0,0,0,1,0,0\n",
    );
    let msg = err_text(eval_files(&csv, PoseFormat::Euroc, &tum_a, PoseFormat::Tum));
    assert!(
        msg.contains("gt.csv:3:") && msg.contains("expected 8 numbers, found 7"),
        "{msg}"
    );

    // A format that cannot be guessed.
    let nine = write(d, "nine.txt", "# c\n1 2 3 4 5 6 7 8 9\n");
    let msg = eval::detect_format(&nine).unwrap_err().to_string();
    assert!(msg.contains("nine.txt:2:"), "{msg}");
}

#[test]
fn degenerate_alignment_and_rpe_are_errors_not_panics() {
    // All positions on a line: Umeyama is impossible, as in evo.
    let poses: Vec<Se3> = (0..10)
        .map(|i| Se3::from_translation(Vec3::new(i as f64, 0.0, 0.0)))
        .collect();
    let s = PoseSeries::from_poses(&poses, None);
    let cfg = EvalConfig {
        alignment: Alignment::Se3,
        ..EvalConfig::default()
    };
    assert!(matches!(
        eval::evaluate(&s, &s, &cfg),
        Err(EvalError::Degenerate(_))
    ));
    let cfg = EvalConfig {
        metric: Metric::Rpe,
        rpe: RpeOptions {
            delta: 100.0,
            unit: DeltaUnit::Meters,
            ..RpeOptions::default()
        },
        ..EvalConfig::default()
    };
    assert!(matches!(
        eval::evaluate(&s, &s, &cfg),
        Err(EvalError::NoPairs { .. })
    ));
    let cfg = EvalConfig {
        metric: Metric::Kitti,
        ..EvalConfig::default()
    };
    assert!(matches!(
        eval::evaluate(&s, &s, &cfg),
        Err(EvalError::Degenerate(_))
    ));
}

// ---------------------------------------------------------------------------------------------
// Alignment semantics beyond the evo table

#[test]
fn sim3_alignment_recovers_a_scaled_and_moved_copy_exactly() {
    // Orthonormal rotations, so that the copy's relative poses equal the original's exactly.
    let gt =
        PoseSeries::from_trajectory(&kitti_series("KITTI_00_gt.txt", 500).to_trajectory(), false);
    let q = Quat::from_euler_angles(0.2, -0.4, 1.1);
    let (s, t) = (0.37, Vec3::new(5.0, -2.0, 30.0));
    let moved: Vec<Se3> = gt
        .rotations()
        .iter()
        .zip(gt.positions())
        .map(|(r, p)| {
            Se3::new(
                q * Quat::from_rotation_matrix(&na::Rotation3::from_matrix(r)),
                q * p * s + t,
            )
        })
        .collect();
    let est = PoseSeries::from_poses(&moved, None);
    let cfg = EvalConfig {
        alignment: Alignment::Sim3,
        ..EvalConfig::default()
    };
    let e = eval::evaluate(&gt, &est, &cfg).unwrap();
    assert!((e.alignment.scale - 1.0 / s).abs() < 1e-12);
    assert!(stats_of(&e).max < 1e-9, "max {}", stats_of(&e).max);
    // RPE after Sim(3) alignment of an exact copy is zero too, in frames and in metres.
    for unit in [DeltaUnit::Frames, DeltaUnit::Meters] {
        let cfg = EvalConfig {
            metric: Metric::Rpe,
            alignment: Alignment::Sim3,
            rpe: RpeOptions {
                delta: 10.0,
                unit,
                relation: RpeRelation::Translation,
                ..RpeOptions::default()
            },
            ..EvalConfig::default()
        };
        let e = eval::evaluate(&gt, &est, &cfg).unwrap();
        assert!(stats_of(&e).max < 1e-9);
    }
}

// ---------------------------------------------------------------------------------------------
// Plot and command line

#[test]
fn plot_shows_both_trajectories_and_the_error_curve() {
    let e = run("evo_ape kitti KITTI_00_gt.txt KITTI_00_ORB.txt -a");
    let dir = tempdir();
    let out = dir.path().join("sub/ape.png");
    eval::plot::write_plot(&out, &e).unwrap();
    let img = image::open(&out).unwrap().to_rgb8();
    assert_eq!(img.dimensions(), (1400, 620));
    let count = |c: [u8; 3]| img.pixels().filter(|p| p.0 == c).count();
    // Ground truth grey and estimate blue in the left panel, the error curve red on the right.
    assert!(count([90, 90, 90]) > 2000, "grey {}", count([90, 90, 90]));
    assert!(
        count([31, 119, 180]) > 2000,
        "blue {}",
        count([31, 119, 180])
    );
    let red_right = img
        .enumerate_pixels()
        .filter(|(x, _, p)| *x > 620 && p.0 == [214, 39, 40])
        .count();
    assert!(red_right > 1000, "red {red_right}");
}

#[test]
fn cli_eval_prints_evo_numbers_as_json_and_writes_a_plot() {
    let dir = shared_data(EVO_DIR);
    let tmp = tempdir();
    let plot = tmp.path().join("rpe.png");
    let svg = tmp.path().join("drift.svg");
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_flowloop"))
        .args(["eval", "--gt"])
        .arg(dir.join("KITTI_00_gt.txt"))
        .arg("--est")
        .arg(dir.join("KITTI_00_ORB.txt"))
        .args([
            "--metric",
            "rpe",
            "--delta",
            "10",
            "--delta-unit",
            "m",
            "--json",
            "--plot",
        ])
        .arg(&plot)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["pairs"], 354);
    assert!(agrees(v["rmse"].as_f64().unwrap(), 0.23676346946465107));
    for key in ["rmse", "mean", "median", "std", "min", "max", "sse"] {
        assert!(v[key].is_f64(), "{key}");
    }
    assert!(plot.is_file());

    let out = std::process::Command::new(env!("CARGO_BIN_EXE_flowloop"))
        .args(["eval", "--gt"])
        .arg(dir.join("KITTI_00_gt.txt"))
        .arg("--est")
        .arg(dir.join("KITTI_00_ORB.txt"))
        .args(["--format", "kitti", "--metric", "kitti", "--json", "--plot"])
        .arg(&svg)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert!((v["t_rel_percent"].as_f64().unwrap() - 0.70).abs() < 0.005);
    assert!((v["r_rel_deg_per_100m"].as_f64().unwrap() - 0.25).abs() < 0.005);
    // A `.svg` path gives an SVG plot (its text laid out with the embedded font's metrics).
    let text = std::fs::read_to_string(&svg).unwrap();
    assert!(
        text.starts_with("<svg") && text.contains("error (%)"),
        "{}",
        &text[..200]
    );

    // Bad input: the error names the file and line, and the exit status is non-zero.
    let bad = tmp.path().join("bad.txt");
    fs::write(&bad, format!("{KITTI_ID}\n1 2 3\n")).unwrap();
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_flowloop"))
        .args(["eval", "--format", "kitti", "--gt"])
        .arg(dir.join("KITTI_00_gt.txt"))
        .arg("--est")
        .arg(&bad)
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("bad.txt:2:"), "{err}");
}
