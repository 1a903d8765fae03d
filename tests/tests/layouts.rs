//! The training package reads the sensor layouts (channel order, joint-angle channels) from
//! `training/exo_train/layouts.json`, generated here from `exo_schemas::layout`: one
//! declaration for Rust and Python. `EXO_BLESS=1 cargo test --test layouts` rewrites it.

use std::path::Path;

#[test]
fn the_training_package_reads_the_schemas_own_layouts() {
    let layouts: Vec<_> = exo_schemas::layout::LAYOUT_IDS
        .iter()
        .map(|id| exo_schemas::layout(id).expect("a shipped layout"))
        .collect();
    let want = serde_json::to_string_pretty(&layouts).expect("layouts serialise") + "\n";
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../training/exo_train/layouts.json");
    if std::env::var_os("EXO_BLESS").is_some() {
        std::fs::write(&path, &want).expect("writing layouts.json");
    }
    let have = std::fs::read_to_string(&path).unwrap_or_default();
    assert!(
        have == want,
        "{} is not the schemas' layouts: regenerate it with `EXO_BLESS=1 cargo test --test layouts`",
        path.display()
    );
}
