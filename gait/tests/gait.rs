//! The shared definitions: the Fourier basis the refit uses is the one the templates are
//! smoothed with, and the transition rule.

use exo_gait::recording::transition_flags;
use exo_gait::templates::{fourier_basis, fourier_coefficients, fourier_eval};
use exo_schemas::Terrain;

#[test]
fn the_basis_is_the_order_of_the_coefficients() {
    // A curve with known harmonics: its coefficients dotted with the basis give it back.
    let n = 100;
    let y: Vec<f64> = (0..n)
        .map(|i| {
            let p = i as f64 / n as f64;
            2.0 + 3.0 * (std::f64::consts::TAU * p).cos()
                - 0.5 * (2.0 * std::f64::consts::TAU * p).sin()
        })
        .collect();
    let c = fourier_coefficients(&y, 3);
    let mut r = vec![0.0; c.len()];
    for phi in [0.0, 0.13, 0.5, 0.97] {
        fourier_basis(phi, &mut r);
        let dot: f64 = r.iter().zip(&c).map(|(a, b)| a * b).sum();
        assert!(
            (dot - fourier_eval(&c, phi)).abs() < 1e-9,
            "{phi}: {dot} vs {}",
            fourier_eval(&c, phi)
        );
    }
    assert!(
        (c[1] - 3.0).abs() < 1e-9 && (c[4] + 0.5).abs() < 1e-9,
        "{c:?}"
    );
    fourier_basis(0.3, &mut []); // an empty row is no row, not a panic
}

#[test]
fn a_sample_within_a_stride_of_a_terrain_change_is_a_transition() {
    // 100 Hz, strides of 1 s (rate 0.01 per sample): LW for 3 s, then SA.
    let t: Vec<f64> = (0..600).map(|i| i as f64 / 100.0).collect();
    let terrain: Vec<Terrain> = (0..600)
        .map(|i| if i < 300 { Terrain::LW } else { Terrain::SA })
        .collect();
    let f = transition_flags(&t, &terrain, &vec![0.01; 600], 100.0);
    assert!(!f[100] && !f[450], "far from the change");
    assert!(
        f[250] && f[299] && f[300] && f[350],
        "within a stride of it"
    );
}
