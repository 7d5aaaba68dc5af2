// Common to every kernel of the wgpu backend.

// The thread index of a 1-D kernel of 256-thread workgroups dispatched as a
// 2-D grid (`grid_1d` folds large counts into y).
fn linear_id(wid: vec3<u32>, nwg: vec3<u32>, lid: u32) -> u32 {
    return (wid.y * nwg.x + wid.x) * 256u + lid;
}

// erf with |error| < 1.2e-7 (W. J. Cody's rational approximations, as in
// most libms, in two ranges).
fn erf_approx(x: f32) -> f32 {
    let a = abs(x);
    var r: f32;
    if (a < 0.84375) {
        let z = x * x;
        let p = 1.28379166e-01 + z * (-3.25042108e-01 + z * (-2.84817495e-02 + z * (-5.77027029e-03 + z * -2.37630166e-05)));
        let q = 1.0 + z * (3.97917223e-01 + z * (6.50222499e-02 + z * (5.08130628e-03 + z * (1.32494738e-04 + z * -3.96022827e-06))));
        return x + x * (p / q);
    }
    if (a < 1.25) {
        let s = a - 1.0;
        let p = -2.36211856e-03 + s * (4.14856118e-01 + s * (-3.72207876e-01 + s * (3.18346619e-01 + s * (-1.10894694e-01 + s * (3.54783043e-02 + s * -2.16637559e-03)))));
        let q = 1.0 + s * (1.06420880e-01 + s * (5.40397918e-01 + s * (7.18286545e-02 + s * (1.26171216e-01 + s * (1.36370839e-02 + s * 1.19844998e-02)))));
        r = 8.45062911e-01 + p / q;
    } else if (a < 6.0) {
        let s = 1.0 / (a * a);
        var p: f32;
        var q: f32;
        if (a < 2.857143) {
            p = -9.86494403e-03 + s * (-6.93858051e-01 + s * (-1.05586262e+01 + s * (-6.23753357e+01 + s * (-1.62396669e+02 + s * (-1.84605093e+02 + s * (-8.12874355e+01 + s * -9.81432934e+00))))));
            q = 1.0 + s * (1.96512716e+01 + s * (1.37657754e+02 + s * (4.34565877e+02 + s * (6.45387271e+02 + s * (4.29008140e+02 + s * (1.08635005e+02 + s * (6.57024977e+00 + s * -6.04244152e-02)))))));
        } else {
            p = -9.86494292e-03 + s * (-7.99283237e-01 + s * (-1.77579549e+01 + s * (-1.60636384e+02 + s * (-6.37566443e+02 + s * (-1.02509513e+03 + s * -4.83519191e+02)))));
            q = 1.0 + s * (3.03380607e+01 + s * (3.25792512e+02 + s * (1.53672958e+03 + s * (3.19985821e+03 + s * (2.55305040e+03 + s * (4.74528541e+02 + s * -2.24409524e+01))))));
        }
        r = 1.0 - exp(-a * a - 0.5625 + p / q) / a;
    } else {
        r = 1.0;
    }
    return select(-r, r, x >= 0.0);
}

fn gelu(x: f32) -> f32 {
    return 0.5 * x * (1.0 + erf_approx(x * 0.70710678118654752));
}

fn sigmoid(x: f32) -> f32 {
    return 1.0 / (1.0 + exp(-x));
}

// tanh that stays finite for large |x| (some drivers compute it from exp).
fn tanh_safe(x: f32) -> f32 {
    return tanh(clamp(x, -15.0, 15.0));
}

// Activation codes: 0 none, 1 GELU, 2 ReLU, 3 sigmoid, 4 tanh.
fn activate(x: f32, act: u32) -> f32 {
    switch act {
        case 1u: { return gelu(x); }
        case 2u: { return max(x, 0.0); }
        case 3u: { return sigmoid(x); }
        case 4u: { return tanh_safe(x); }
        default: { return x; }
    }
}

// logit(x, e) with x clamped to [e, 1 - e].
fn logit_eps(x: f32, e: f32) -> f32 {
    let c = clamp(x, e, 1.0 - e);
    return log(c / (1.0 - c));
}
