//! g2o graphs (SE(2) / SE(3) vertices, edges, FIX): an error names the file (and line); a graph
//! that reads is written and read back with the same nodes and edges.
#![no_main]

use flowloop::pose_graph::{format_g2o, read_g2o_with_report};
use flowloop_fuzz::{assert_names, file};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let path = file("in.g2o", data);
    match read_g2o_with_report(&path) {
        Ok((g, report)) => {
            if let Some(w) = report.warning() {
                assert_names(&w, &path);
            }
            let out = file("out.g2o", format_g2o(&g).as_bytes());
            let (back, again) = read_g2o_with_report(&out).expect("read what was written");
            assert_eq!(back.num_nodes(), g.num_nodes());
            assert_eq!(back.num_edges(), g.num_edges());
            assert!(again.coupling_dropped.is_empty());
        }
        Err(e) => assert_names(&e, &path),
    }
});
