//! The TOML pipeline configuration: an error names the origin; a configuration that reads is
//! written and read back to the same text (unknown keys are errors, so nothing is dropped).
#![no_main]

use flowloop::pipeline::SlamConfig;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    match SlamConfig::from_toml_str(text, "fuzz.toml") {
        Ok(c) => {
            if let Ok(written) = toml::to_string(&c) {
                let back = SlamConfig::from_toml_str(&written, "written.toml")
                    .unwrap_or_else(|e| panic!("{e}\n{written}"));
                assert_eq!(
                    toml::to_string(&back).ok().as_deref(),
                    Some(written.as_str())
                );
            }
        }
        Err(e) => assert!(e.to_string().contains("fuzz.toml"), "{e}"),
    }
});
