//! Issue 22's analytic tests of `arthrocut::eval`: a parallel offset, a tilt against its closed
//! form, an unexecuted plane, and SPL for the shortest path and for detours. Each test states
//! the sampling error it allows and prints what it measured (`--nocapture`).

use std::path::Path;

use arthrocut::eval::{
    BladeGeometry, EpisodeRecord, EvalConfig, PlaneExecution, PlaneFrame, Sampling, Table, chamfer,
    executed_surface, grid_in_polygon, plane_reference_path, polyline_length_mm, score_episode,
};
use arthrocut::geom::Pose;
use arthrocut::ingest::case::{Bone, Plan, PlannedPlane, ResectionWindow, read_json};
use nalgebra::{Matrix3, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};

/// Side of the square test patch, mm.
const A_MM: f64 = 20.0;

/// A plane through the origin, normal +z, cut along +x, with the square window
/// `[−a/2, a/2]²` centred on its entry point.
fn square_plane() -> PlannedPlane {
    let h = A_MM / 2.0;
    PlannedPlane {
        id: "tibial".into(),
        bone: Bone::Tibia,
        normal: [0.0, 0.0, 1.0],
        offset_mm: 0.0,
        resection_mm: 9.0,
        cut_depth_mm: A_MM,
        entry_mm: [0.0; 3],
        cut_direction: [1.0, 0.0, 0.0],
        window: Some(ResectionWindow {
            polygon_mm: vec![[-h, -h], [h, -h], [h, h], [-h, h]],
        }),
    }
}

/// `ct_from_blade` with the blade lying in `plane` (x along the cut, z along the normal),
/// rotated by `tilt_rad` about its x axis, teeth at frame coordinates `(u, v, h)`.
fn blade(plane: &PlannedPlane, u: f64, v: f64, h: f64, tilt_rad: f64) -> Pose {
    let f = PlaneFrame::of_plane(plane).unwrap();
    let r = Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[f.u, f.v, f.normal]));
    Pose::from_parts(
        Translation3::from(f.point(u, v, h).coords),
        UnitQuaternion::from_rotation_matrix(&r)
            * UnitQuaternion::from_axis_angle(&Vector3::x_axis(), tilt_rad),
    )
}

/// A stroke along the cut: teeth from 5 mm before the entry to the cut's end, 1 mm steps.
fn stroke(plane: &PlannedPlane, h: f64, tilt_rad: f64) -> Vec<Pose> {
    let steps = (plane.cut_depth_mm + 5.0).ceil() as usize;
    (0..=steps)
        .map(|k| {
            let u = (-5.0 + k as f64).min(plane.cut_depth_mm + 1.0);
            blade(plane, u, 0.0, h, tilt_rad)
        })
        .collect()
}

#[test]
fn parallel_patch_at_distance_d_gives_d() {
    let plane = square_plane();
    let sampling = Sampling::default();
    let s = sampling.spacing_mm().unwrap();
    let frame = PlaneFrame::of_plane(&plane).unwrap();
    let planned = frame.planned_patch(&plane, &sampling).unwrap();
    assert_eq!(planned.len(), 1600, "20 × 20 mm at 4 points/mm²");
    for d in [0.25, 1.0, 1.5, 3.0] {
        // Executed from blade poses: it shares the planned grid, so every nearest neighbour
        // is the sample straight above and the error is rounding only (stated: 1e-9 mm).
        let e = executed_surface(
            &plane,
            &stroke(&plane, d, 0.0),
            &BladeGeometry::default(),
            &sampling,
            75.0,
        )
        .unwrap();
        assert_eq!(e.coverage, 1.0);
        let c = chamfer(&planned, &e.points).unwrap();
        println!(
            "offset {d} mm, blade-swept: mean {:.12}, sum {:.12}, max {:.12}",
            c.mean_mm, c.sum_mm, c.max_mm
        );
        assert!((c.mean_mm - d).abs() < 1e-9);
        assert!((c.sum_mm - 2.0 * d).abs() < 1e-9);
        assert!((c.max_mm - d).abs() < 1e-9);

        // An executed patch sampled on another grid (rotated 30° in the plane): each nearest
        // neighbour is at most the grid's covering radius s/√2 sideways, and a sample near the
        // window's edge at most s·√2 from the other set, so the stated bound is
        // d ≤ deviation ≤ √(d² + 2s²).
        let rot = Rotation3::from_axis_angle(&Vector3::z_axis(), 30f64.to_radians());
        let inv = rot.inverse();
        let window = PlaneFrame::window_polygon(&plane).unwrap();
        let rotated: Vec<[f64; 2]> = window
            .iter()
            .map(|p| {
                let q = inv * Vector3::new(p[0], p[1], 0.0);
                [q.x, q.y]
            })
            .collect();
        let other: Vec<Point3<f64>> = grid_in_polygon(&rotated, s)
            .into_iter()
            .map(|[u, v]| Point3::from(rot * Vector3::new(u, v, 0.0)) + frame.normal * d)
            .collect();
        let c = chamfer(&planned, &other).unwrap();
        let bound = (d * d + 2.0 * s * s).sqrt();
        println!(
            "offset {d} mm, rotated grid: mean {:.6} (error {:+.6}, bound {:.6})",
            c.mean_mm,
            c.mean_mm - d,
            bound - d
        );
        assert!(c.mean_mm >= d - 1e-12 && c.mean_mm <= bound, "{c:?}");
    }
}

#[test]
fn tilt_matches_the_closed_form() {
    // Planned: the square [−a/2, a/2]² in z = 0. Executed: the plane z = v·tan θ (tilted by θ
    // about the centre line v = 0), clipped to the window by projection along the normal.
    // executed → planned: the point (u, v, v tan θ) is |v| tan θ above its foot (u, v, 0),
    //   which is in the window: mean over v uniform on [−a/2, a/2] = (a/4) tan θ.
    // planned → executed: (u, v, 0) is |v| sin θ from the tilted plane, its foot has
    //   v' = v cos²θ, inside the clipped patch: mean = (a/4) sin θ.
    // So mean variant = (a/8)(tan θ + sin θ), sum = (a/4)(tan θ + sin θ), max = (a/2) tan θ.
    //
    // Sampling (cell centres, s = 0.5 mm, a/s even): executed → planned is exact, since the
    // mean of |v| over the centres is a/4 and the sample below is the nearest. planned →
    // executed: the nearest executed sample lies ≤ s/2 in v from the foot, so each distance
    // is ≤ √(D² + (s / (2 cos θ))²); stated bound on the mean variant: s / (4 cos θ).
    // max: the outermost centres |v| = a/2 − s/2, so max = (a/2 − s/2) tan θ exactly.
    let plane = square_plane();
    let sampling = Sampling::default();
    let s = sampling.spacing_mm().unwrap();
    let frame = PlaneFrame::of_plane(&plane).unwrap();
    let planned = frame.planned_patch(&plane, &sampling).unwrap();
    for theta_deg in [1.0f64, 3.0, 5.0, 10.0, 20.0] {
        let t = theta_deg.to_radians();
        let e = executed_surface(
            &plane,
            &stroke(&plane, 0.0, t),
            &BladeGeometry::default(),
            &sampling,
            75.0,
        )
        .unwrap();
        assert_eq!(e.coverage, 1.0, "25 mm × cos θ covers the 20 mm window");
        let c = chamfer(&planned, &e.points).unwrap();
        let ep = A_MM / 4.0 * t.tan();
        let pe = A_MM / 4.0 * t.sin();
        let closed = (ep + pe) / 2.0;
        let bound = s / (4.0 * t.cos());
        println!(
            "tilt {theta_deg}°: mean {:.6} vs (a/8)(tan θ + sin θ) = {closed:.6} (error {:+.6}, bound {bound:.4}); \
             planned→executed {:.6} vs {pe:.6}; executed→planned {:.9} vs {ep:.9}; max {:.9}",
            c.mean_mm,
            c.mean_mm - closed,
            c.planned_to_executed_mean_mm,
            c.executed_to_planned_mean_mm,
            c.max_mm,
        );
        assert!((c.executed_to_planned_mean_mm - ep).abs() < 1e-9);
        assert!(c.planned_to_executed_mean_mm >= pe - 1e-9);
        assert!(c.planned_to_executed_mean_mm - pe <= 2.0 * bound);
        assert!((c.mean_mm - closed).abs() <= bound);
        assert!((c.sum_mm - 2.0 * c.mean_mm).abs() < 1e-12);
        assert!((c.max_mm - (A_MM / 2.0 - s / 2.0) * t.tan()).abs() < 1e-9);
    }
}

fn fixture_plan() -> Vec<PlannedPlane> {
    let plan: Plan =
        read_json(&Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/tiny/plan.json")).unwrap();
    plan.planes
}

/// The end-effector path of a plane's phase along its reference polyline, each leg cut into
/// ten collinear pieces, with an optional out-and-back `detour_mm` excursion at the stand-off.
fn path(plane: &PlannedPlane, start: Point3<f64>, detour_mm: f64) -> Vec<Point3<f64>> {
    let w = plane_reference_path(plane, start, &Default::default());
    let mut out = vec![w[0]];
    for (k, leg) in w.windows(2).enumerate() {
        for i in 1..=10 {
            out.push(leg[0] + (leg[1] - leg[0]) * (i as f64 / 10.0));
        }
        if k == 0 && detour_mm > 0.0 {
            let n = Vector3::from(plane.normal);
            out.push(leg[1] + n * (detour_mm / 2.0));
            out.push(leg[1]);
        }
    }
    out
}

/// A perfect execution of every plane of `plan`, offset by `offset_mm[k]` along plane k's
/// normal, each phase starting where the previous cut ended.
fn executions(plan: &[PlannedPlane], offset_mm: &[f64], detour_mm: &[f64]) -> Vec<PlaneExecution> {
    let mut start = Point3::new(0.0, -150.0, 100.0);
    plan.iter()
        .enumerate()
        .map(|(k, p)| {
            let e = PlaneExecution {
                plane_id: p.id.clone(),
                cut_poses: stroke(p, offset_mm[k], 0.0),
                path_mm: path(p, start, detour_mm[k]),
            };
            start = *e.path_mm.last().unwrap();
            e
        })
        .collect()
}

#[test]
fn an_unexecuted_plane_fails_the_episode() {
    let plan = fixture_plan();
    let cfg = EvalConfig::default();
    let all = executions(&plan, &[0.0; 6], &[0.0; 6]);
    let ok = score_episode(&plan, &all, &cfg).unwrap();
    assert!(ok.success);
    assert!(ok.mean_deviation_mm.unwrap().abs() < 1e-9);
    assert!(ok.planes.iter().all(|p| p.success && p.coverage == 1.0));

    for missing in 0..6 {
        let mut some = all.clone();
        some.remove(missing);
        let e = score_episode(&plan, &some, &cfg).unwrap();
        assert!(!e.success, "without {}", plan[missing].id);
        assert_eq!(e.mean_deviation_mm, None);
        assert_eq!(e.spl, 0.0);
        assert!(!e.planes[missing].executed && !e.planes[missing].success);
        assert_eq!(e.planes.iter().filter(|p| p.success).count(), 5);
    }
    // Executed but off the window entirely (the blade stops before the entry): unexecuted.
    let mut short = all.clone();
    short[2].cut_poses = vec![blade(&plan[2], -95.0, 0.0, 0.0, 0.0)];
    let e = score_episode(&plan, &short, &cfg).unwrap();
    assert!(!e.planes[2].executed && !e.success);
}

#[test]
fn success_is_the_mean_over_six_planes_against_delta() {
    let plan = fixture_plan();
    let cfg = EvalConfig::default();
    // One plane 8.9 mm off: mean 8.9 / 6 = 1.483 ≤ 1.5, the episode succeeds while that
    // plane fails its own δ; 9.1 mm: mean 1.517 > 1.5, the episode fails.
    for (off, want) in [(8.9, true), (9.1, false)] {
        let mut o = [0.0; 6];
        o[5] = off;
        let e = score_episode(&plan, &executions(&plan, &o, &[0.0; 6]), &cfg).unwrap();
        let mean = e.mean_deviation_mm.unwrap();
        assert!((mean - off / 6.0).abs() < 1e-9, "{mean}");
        assert_eq!(e.success, want, "offset {off}");
        assert!(!e.planes[5].success);
        assert!(
            (e.spl - if want { 1.0 } else { 0.0 }).abs() < 1e-12,
            "{}",
            e.spl
        );
    }
    let strict = EvalConfig {
        criterion: arthrocut::eval::SuccessCriterion { delta_mm: 1.0 },
        ..cfg
    };
    let mut o = [0.0; 6];
    o[0] = 6.6;
    let e = score_episode(&plan, &executions(&plan, &o, &[0.0; 6]), &strict).unwrap();
    assert!(!e.success, "1.1 mm > δ = 1 mm");
}

#[test]
fn spl_is_one_on_the_shortest_path_and_the_ratio_on_detours() {
    let plan = fixture_plan();
    let cfg = EvalConfig::default();
    let e = score_episode(&plan, &executions(&plan, &[0.0; 6], &[0.0; 6]), &cfg).unwrap();
    for p in &e.planes {
        assert!((p.spl - 1.0).abs() < 1e-12, "{}: {}", p.plane, p.spl);
    }
    assert!((e.spl - 1.0).abs() < 1e-12);

    // A detour as long as the plane's shortest path doubles it: SPL 0.5.
    let lens: Vec<f64> = executions(&plan, &[0.0; 6], &[0.0; 6])
        .iter()
        .map(|x| polyline_length_mm(&x.path_mm))
        .collect();
    let e = score_episode(&plan, &executions(&plan, &[0.0; 6], &lens), &cfg).unwrap();
    for p in &e.planes {
        assert!((p.spl - 0.5).abs() < 1e-9, "{}: {}", p.plane, p.spl);
    }
    assert!((e.spl - 0.5).abs() < 1e-9);

    // A 3ℓ detour on one plane only: that plane 1/4, the episode ℓ / (ℓ + 3ℓ_k).
    let mut d = [0.0; 6];
    d[1] = 3.0 * lens[1];
    let e = score_episode(&plan, &executions(&plan, &[0.0; 6], &d), &cfg).unwrap();
    let total: f64 = lens.iter().sum();
    println!(
        "episode ℓ = {total:.3} mm, plane 1 ℓ = {:.3} mm, SPL {:.6}",
        lens[1], e.spl
    );
    assert!((e.planes[1].spl - 0.25).abs() < 1e-9);
    assert!((e.spl - total / (total + 3.0 * lens[1])).abs() < 1e-9);
    // A failed episode scores 0 whatever its path.
    let mut o = [0.0; 6];
    o[3] = 12.0;
    let e = score_episode(&plan, &executions(&plan, &o, &[0.0; 6]), &cfg).unwrap();
    assert_eq!((e.success, e.spl), (false, 0.0));
}

#[test]
fn tables_count_k_of_n_and_spl_mean_sd() {
    let plan = fixture_plan();
    let cfg = EvalConfig::default();
    let lens: Vec<f64> = executions(&plan, &[0.0; 6], &[0.0; 6])
        .iter()
        .map(|x| polyline_length_mm(&x.path_mm))
        .collect();
    let mut records = Vec::new();
    for run in 0..7u32 {
        // "exact": every run perfect. "detour": runs 0–3 double every path (SPL 0.5).
        // "miss": the tibial plane is skipped in runs 0–1.
        let exact = executions(&plan, &[0.0; 6], &[0.0; 6]);
        let detour = executions(&plan, &[0.0; 6], if run < 4 { &lens } else { &[0.0; 6] });
        let mut miss = exact.clone();
        if run < 2 {
            miss.retain(|x| x.plane_id != "tibial");
        }
        for (method, ex) in [("exact", exact), ("detour", detour), ("miss", miss)] {
            records.push(EpisodeRecord {
                method: method.into(),
                run,
                score: score_episode(&plan, &ex, &cfg).unwrap(),
            });
        }
    }
    let t = Table::from_episodes(&records);
    assert_eq!(t.rows.len(), 3);
    let (exact, detour, miss) = (&t.rows[0], &t.rows[1], &t.rows[2]);
    assert_eq!((exact.episode.successes, exact.episode.episodes), (7, 7));
    assert!((exact.episode.spl_mean - 1.0).abs() < 1e-12 && exact.episode.spl_sd.abs() < 1e-12);
    // SPL 4 × 0.5 + 3 × 1 over 7: mean 5/7, sample SD √((4·(3/14)² + 3·(2/7)²)/6) = √(1/14) = 0.267.
    assert!((detour.episode.spl_mean - 5.0 / 7.0).abs() < 1e-9);
    let want_sd = {
        let xs = [0.5, 0.5, 0.5, 0.5, 1.0, 1.0, 1.0];
        let m = 5.0 / 7.0;
        (xs.iter().map(|x: &f64| (x - m).powi(2)).sum::<f64>() / 6.0).sqrt()
    };
    assert!((detour.episode.spl_sd - want_sd).abs() < 1e-9);
    assert_eq!((miss.episode.successes, miss.episode.episodes), (5, 7));
    let tibial = miss.planes.iter().find(|c| c.plane == "tibial").unwrap();
    assert_eq!(tibial.successes, 5);
    assert!(
        miss.planes
            .iter()
            .filter(|c| c.plane != "tibial")
            .all(|c| c.successes == 7)
    );
    let md = t.to_markdown();
    println!("{md}");
    assert!(
        md.contains("| miss | 7/7 | 7/7 | 7/7 | 7/7 | 7/7 | 5/7 | 5/7 |"),
        "{md}"
    );
    assert!(md.contains("| detour | 0.714 ± 0.267"), "{md}");
    let json: serde_json::Value = serde_json::from_str(&t.to_json()).unwrap();
    assert_eq!(json["rows"][2]["episode"]["successes"], 5);
}
