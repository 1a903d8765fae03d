//! The labeller calibrations that ship with the layouts (`cloud/calibrations/`,
//! `exo_cloud::labels::calibration::Calibration::shipped`): the cloud never simulates, so these files are
//! what a store without a calibration of its own labels with. Each is the fit on the simulated
//! walking `SHIPPED_CALIBRATION_SOURCE` names; `EXO_BLESS=1 cargo test --test calibrations`
//! rewrites them.

use exo_cloud::labels::calibration::{
    Calibration, SHIPPED_CALIBRATIONS, SHIPPED_CALIBRATION_SOURCE,
};
use std::path::Path;

#[test]
fn each_shipped_calibration_is_the_fit_on_its_simulated_walking() {
    let (seed, subjects, minutes) = SHIPPED_CALIBRATION_SOURCE;
    for (layout, rate, text) in SHIPPED_CALIBRATIONS {
        let recs = exo_sim::simulate_sessions(layout, rate, seed, 0..subjects, minutes).unwrap();
        let fit = Calibration::fit(
            &recs,
            &format!("simulator seed {seed}, {subjects} subjects × {minutes} min"),
        )
        .unwrap();
        let want = serde_json::to_string_pretty(&fit).unwrap() + "\n";
        let name = format!("{layout}-{rate}hz.json");
        if std::env::var_os("EXO_BLESS").is_some() {
            let p = Path::new(env!("CARGO_MANIFEST_DIR"))
                .join("../cloud/calibrations")
                .join(&name);
            std::fs::write(&p, &want).unwrap();
            continue;
        }
        assert!(
            text == want,
            "cloud/calibrations/{name} is not the fit on its simulated walking: regenerate it with \
             `EXO_BLESS=1 cargo test --test calibrations`"
        );
        let shipped = Calibration::shipped(layout, rate).unwrap();
        assert_eq!(serde_json::to_string_pretty(&shipped).unwrap() + "\n", want);
    }
}

#[test]
fn a_layout_or_rate_without_a_shipped_calibration_says_how_to_make_one() {
    let e = Calibration::shipped("hipexo10", 200.0)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("hipexo10 at 200 Hz") && e.contains("exo-cloud labels calibrate"),
        "{e}"
    );
    assert!(Calibration::shipped("nope", 100.0).is_err());
}
