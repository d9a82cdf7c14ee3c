//! `strata solve` and `strata kin` as a user runs them (docs/ARCHITECTURE.md §9): the binary, JSON in
//! and out, checked against computations done here — least squares and the hierarchy's
//! closed form for solve, the standard DH model, finite differences and a hand-derived
//! planar arm for kin — and their refusals of bad input.

use nalgebra::{DMatrix, DVector, Matrix3, Matrix4};
use serde_json::{json, Value};
use std::io::Write;
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicUsize, Ordering};

// ---------------------------------------------------------------------------------------
// Running the binary

struct Run {
    code: Option<i32>,
    stdout: String,
    stderr: String,
}

fn strata(args: &[&str], stdin: Option<&str>) -> Run {
    let mut child = Command::new(env!("CARGO_BIN_EXE_strata"))
        .args(args)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("strata starts");
    {
        // Dropping the handle closes stdin, so a reader sees EOF.
        let mut input = child.stdin.take().unwrap();
        if let Some(text) = stdin {
            input.write_all(text.as_bytes()).unwrap();
        }
    }
    let out = child.wait_with_output().unwrap();
    Run { code: out.status.code(), stdout: String::from_utf8(out.stdout).unwrap(), stderr: String::from_utf8(out.stderr).unwrap() }
}

/// Runs successfully and parses stdout as JSON.
fn ok_json(args: &[&str], stdin: Option<&str>) -> Value {
    let run = strata(args, stdin);
    assert_eq!(run.code, Some(0), "strata {args:?} failed: {}", run.stderr);
    serde_json::from_str(&run.stdout).unwrap_or_else(|e| panic!("stdout is not JSON ({e}): {}", run.stdout))
}

/// Exits 2 with nothing on stdout and one line on stderr that contains every `needle`.
fn refused(args: &[&str], stdin: Option<&str>, needles: &[&str]) -> String {
    let run = strata(args, stdin);
    assert_eq!(run.code, Some(2), "strata {args:?} should exit 2; stdout {} stderr {}", run.stdout, run.stderr);
    assert!(run.stdout.is_empty(), "nothing on stdout when refused: {}", run.stdout);
    let line = run.stderr.strip_suffix('\n').unwrap_or(&run.stderr);
    assert!(!line.is_empty() && !line.contains('\n'), "one line on stderr, got {:?}", run.stderr);
    assert!(line.starts_with("strata: "), "{line}");
    for needle in needles {
        assert!(line.contains(needle), "stderr {line:?} does not mention {needle:?}");
    }
    line.to_owned()
}

/// A file under the temp dir with a name no other test or run uses; removed on drop.
struct TempFile(PathBuf);

impl TempFile {
    fn new(label: &str, contents: &str) -> Self {
        static COUNTER: AtomicUsize = AtomicUsize::new(0);
        let name = format!("strata-cli-test-{}-{}-{label}", std::process::id(), COUNTER.fetch_add(1, Ordering::SeqCst));
        let path = std::env::temp_dir().join(name);
        std::fs::write(&path, contents).unwrap();
        TempFile(path)
    }
    fn path(&self) -> &str {
        self.0.to_str().unwrap()
    }
}

impl Drop for TempFile {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.0);
    }
}

/// SplitMix64: the same numbers on every run.
struct Rng(u64);

impl Rng {
    fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^= z >> 31;
        lo + (hi - lo) * ((z >> 11) as f64 / (1u64 << 53) as f64)
    }
    fn matrix(&mut self, r: usize, c: usize) -> DMatrix<f64> {
        DMatrix::from_fn(r, c, |_, _| self.uniform(-1.0, 1.0))
    }
    fn vector(&mut self, n: usize) -> DVector<f64> {
        DVector::from_fn(n, |_, _| self.uniform(-1.0, 1.0))
    }
}

fn numbers(v: &Value) -> Vec<f64> {
    v.as_array()
        .unwrap_or_else(|| panic!("not an array: {v}"))
        .iter()
        .map(|x| x.as_f64().unwrap_or_else(|| panic!("not a number: {x}")))
        .collect()
}

fn matrix(v: &Value) -> DMatrix<f64> {
    let rows: Vec<Vec<f64>> = v.as_array().unwrap().iter().map(numbers).collect();
    let c = rows.first().map_or(0, Vec::len);
    assert!(rows.iter().all(|r| r.len() == c), "ragged matrix {v}");
    DMatrix::from_fn(rows.len(), c, |r, k| rows[r][k])
}

fn rows_json(a: &DMatrix<f64>) -> Value {
    json!(a.row_iter().map(|r| r.iter().copied().collect::<Vec<f64>>()).collect::<Vec<_>>())
}

fn vec_json(v: &DVector<f64>) -> Value {
    json!(v.iter().copied().collect::<Vec<f64>>())
}

// ---------------------------------------------------------------------------------------
// strata solve

/// A solve input with the given tasks (id, priority, A, λ).
fn problem(n: usize, method: &str, tasks: &[(&str, u32, &DMatrix<f64>, &DVector<f64>)]) -> Value {
    json!({
        "n": n,
        "method": method,
        "tasks": tasks.iter().map(|(id, p, a, l)| json!({"id": id, "priority": p, "A": rows_json(a), "lambda": vec_json(l)})).collect::<Vec<_>>(),
    })
}

fn solve(input: &Value, extra: &[&str]) -> Value {
    let mut args = vec!["solve"];
    args.extend_from_slice(extra);
    ok_json(&args, Some(&input.to_string()))
}

fn qdot(out: &Value) -> DVector<f64> {
    DVector::from_vec(numbers(&out["qdot_v"]))
}

/// Aᵀ(AAᵀ)⁻¹λ: the minimum-norm exact solution for a full-row-rank A.
fn min_norm(a: &DMatrix<f64>, lambda: &DVector<f64>) -> DVector<f64> {
    a.transpose() * (a * a.transpose()).try_inverse().unwrap() * lambda
}

/// Orthonormal basis of ker A from the eigenvectors of AᵀA with eigenvalue ≈ 0.
fn kernel_basis(a: &DMatrix<f64>) -> DMatrix<f64> {
    let eig = (a.transpose() * a).symmetric_eigen();
    let keep: Vec<usize> = (0..a.ncols()).filter(|&k| eig.eigenvalues[k].abs() < 1e-10).collect();
    eig.eigenvectors.select_columns(keep.iter())
}

#[test]
fn solve_output_has_the_contract_fields_and_shapes() {
    let mut rng = Rng(1);
    let (a1, l1, a2, l2) = (rng.matrix(2, 6), rng.vector(2), rng.matrix(3, 6), rng.vector(3));
    let out = solve(&problem(6, "eq26", &[("a", 1, &a1, &l1), ("b", 4, &a2, &l2)]), &[]);
    let obj = out.as_object().expect("an object");
    assert_eq!(numbers(&obj["qdot_v"]).len(), 6, "qdot_v has n entries");
    let levels = obj["levels"].as_array().unwrap();
    assert_eq!(levels.len(), 2);
    for (level, priority) in levels.iter().zip([1, 4]) {
        assert_eq!(level["priority"].as_u64(), Some(priority), "{level}");
        assert!(level["residual"].as_f64().is_some_and(|r| r >= 0.0), "{level}");
    }
    assert!(!obj.contains_key("median_ns"), "median_ns only with --repeat");
}

#[test]
fn solve_single_full_rank_level_is_the_least_squares_solution() {
    let mut rng = Rng(2);
    for method in ["eq26", "eq27"] {
        // Wide, full row rank: the exact solution of least norm.
        for (m, n) in [(1, 7), (3, 7), (2, 4), (5, 5)] {
            let (a, lambda) = (rng.matrix(m, n), rng.vector(m));
            let out = solve(&problem(n, method, &[("t", 1, &a, &lambda)]), &[]);
            let expected = min_norm(&a, &lambda);
            let q = qdot(&out);
            assert!((&q - &expected).amax() < 1e-9, "{method} {m}×{n}: q̇ = {q}, least squares {expected}");
            assert!(out["levels"][0]["residual"].as_f64().unwrap() < 1e-9);
        }
        // Tall, full column rank: the least-squares solution, with its residual reported.
        let (a, lambda) = (rng.matrix(7, 3), rng.vector(7));
        let out = solve(&problem(3, method, &[("t", 1, &a, &lambda)]), &[]);
        let expected = (a.transpose() * &a).try_inverse().unwrap() * a.transpose() * &lambda;
        let q = qdot(&out);
        assert!((&q - &expected).amax() < 1e-9, "{method} 7×3: q̇ = {q}, least squares {expected}");
        let residual = (&a * &expected - &lambda).norm();
        let reported = out["levels"][0]["residual"].as_f64().unwrap();
        assert!(residual > 0.1 && (reported - residual).abs() < 1e-9, "{method}: residual {reported}, expected {residual}");
    }
}

#[test]
fn solve_two_levels_keep_the_first_exact_and_follow_eq26_and_eq27() {
    let mut rng = Rng(3);
    let n = 5;
    for _ in 0..5 {
        // 2 + 4 rows on 5 joints: level 1 is feasible, level 2 cannot be met fully.
        let (a1, l1, a2, l2) = (rng.matrix(2, n), rng.vector(2), rng.matrix(4, n), rng.vector(4));
        let input = |method| problem(n, method, &[("low", 2, &a2, &l2), ("high", 1, &a1, &l1)]);
        let q1 = min_norm(&a1, &l1);
        let z = kernel_basis(&a1);
        assert_eq!(z.ncols(), 3);
        let r = &l2 - &a2 * &q1;
        // Eq. 27 is optimal in task space: q1 + Z w with w the least-squares w of A2 Z w = r.
        let a2z = &a2 * &z;
        let w = (a2z.transpose() * &a2z).try_inverse().unwrap() * a2z.transpose() * &r;
        let q27 = &q1 + &z * w;
        // Eq. 26: q1 + N1 A2⁺ r, N1 = Z Zᵀ, A2⁺ = A2ᵀ(A2A2ᵀ)⁻¹ (4 × 5, full row rank).
        let q26 = &q1 + &z * z.transpose() * min_norm(&a2, &r);
        let best = (&a2 * &q27 - &l2).norm();

        for (method, expected) in [("eq26", &q26), ("eq27", &q27)] {
            let out = solve(&input(method), &[]);
            let q = qdot(&out);
            assert!((&q - expected).amax() < 1e-9, "{method}: q̇ = {q}, expected {expected}");
            // The hierarchy: level 1 exact, whatever level 2 wants.
            assert!((&a1 * &q - &l1).norm() < 1e-9, "{method}: level 1 disturbed");
            let levels = out["levels"].as_array().unwrap();
            assert_eq!(levels[0]["priority"], 1, "highest priority first");
            assert_eq!(levels[1]["priority"], 2);
            let res1 = levels[0]["residual"].as_f64().unwrap();
            let res2 = levels[1]["residual"].as_f64().unwrap();
            assert!(res1 < 1e-9, "{method}: feasible level 1 has residual {res1}");
            assert!((res2 - (&a2 * &q - &l2).norm()).abs() < 1e-9, "{method}: reported residual is ‖A₂q̇ − λ₂‖");
            assert!(res2 >= best - 1e-9, "{method}: no q̇ keeping level 1 beats {best}, got {res2}");
        }
        let res26 = (&a2 * &q26 - &l2).norm();
        assert!(res26 > best + 1e-6, "these stacks tell eq26 from eq27 ({res26} vs {best})");
    }
}

#[test]
fn solve_stacks_equal_priorities_into_one_level() {
    let mut rng = Rng(4);
    let (a, l, b, k) = (rng.matrix(1, 4), rng.vector(1), rng.matrix(2, 4), rng.vector(2));
    let out = solve(&problem(4, "eq26", &[("a", 3, &a, &l), ("b", 3, &b, &k)]), &[]);
    let levels = out["levels"].as_array().unwrap();
    assert_eq!(levels.len(), 1);
    assert_eq!(levels[0]["priority"], 3);
    let stacked = DMatrix::from_fn(3, 4, |r, c| if r == 0 { a[(0, c)] } else { b[(r - 1, c)] });
    let lambda = DVector::from_vec(vec![l[0], k[0], k[1]]);
    assert!((qdot(&out) - min_norm(&stacked, &lambda)).amax() < 1e-9);
}

#[test]
fn solve_method_defaults_to_eq26() {
    let mut rng = Rng(5);
    let (a1, l1, a2, l2) = (rng.matrix(2, 5), rng.vector(2), rng.matrix(4, 5), rng.vector(4));
    let mut input = problem(5, "eq26", &[("a", 1, &a1, &l1), ("b", 2, &a2, &l2)]);
    let explicit = qdot(&solve(&input, &[]));
    input.as_object_mut().unwrap().remove("method");
    assert_eq!(qdot(&solve(&input, &[])), explicit);
    input["method"] = json!("eq27");
    assert!((qdot(&solve(&input, &[])) - explicit).amax() > 1e-6, "eq27 is another solution here");
}

#[test]
fn solve_repeat_adds_an_integer_median_ns() {
    let mut rng = Rng(6);
    let (a, l) = (rng.matrix(3, 7), rng.vector(3));
    let input = problem(7, "eq26", &[("t", 1, &a, &l)]);
    let once = solve(&input, &[]);
    let repeated = solve(&input, &["--repeat", "5"]);
    let median = &repeated["median_ns"];
    assert!(median.is_u64(), "median_ns is an integer: {median}");
    assert!(median.as_u64().unwrap() > 0);
    assert_eq!(repeated["qdot_v"], once["qdot_v"], "repeating does not change the answer");
    refused(&["solve", "--repeat", "0"], Some(&input.to_string()), &["--repeat"]);
}

#[test]
fn solve_locked_joints_get_exactly_zero() {
    let mut rng = Rng(7);
    let (a, l) = (rng.matrix(2, 5), rng.vector(2));
    let mut input = problem(5, "eq26", &[("t", 1, &a, &l)]);
    input["locked_joints"] = json!([3, 1]);
    let q = qdot(&solve(&input, &[]));
    assert_eq!(q[1], 0.0);
    assert_eq!(q[3], 0.0);
    // The free joints solve the task alone: A with columns 1 and 3 removed.
    let free = [0, 2, 4];
    let a_free = a.select_columns(free.iter());
    let expected = min_norm(&a_free, &l);
    for (k, &j) in free.iter().enumerate() {
        assert!((q[j] - expected[k]).abs() < 1e-9, "joint {j}: {} vs {}", q[j], expected[k]);
    }
    assert!((&a * &q - &l).norm() < 1e-9);
}

#[test]
fn solve_reads_a_file_and_dash_reads_stdin() {
    let mut rng = Rng(8);
    let (a, l) = (rng.matrix(2, 3), rng.vector(2));
    let input = problem(3, "eq27", &[("t", 1, &a, &l)]).to_string();
    let from_stdin = ok_json(&["solve"], Some(&input));
    let file = TempFile::new("solve.json", &input);
    let from_file = ok_json(&["solve", file.path()], None);
    let from_dash = ok_json(&["solve", "-"], Some(&input));
    assert!((qdot(&from_file) - min_norm(&a, &l)).amax() < 1e-9);
    assert_eq!(from_file["qdot_v"], from_stdin["qdot_v"]);
    assert_eq!(from_dash["qdot_v"], from_stdin["qdot_v"]);
}

/// A valid two-task input to break one field at a time.
fn valid() -> Value {
    json!({
        "n": 3,
        "method": "eq26",
        "tasks": [
            {"id": "reach", "priority": 1, "A": [[1, 0, 0], [0, 1, 0]], "lambda": [0.1, 0.2]},
            {"id": "posture", "priority": 2, "A": [[1, 1, 1]], "lambda": [0.0]},
        ],
    })
}

fn refused_input(input: &str, needles: &[&str]) -> String {
    refused(&["solve"], Some(input), needles)
}

#[test]
fn solve_accepts_the_valid_input_the_refusal_tests_break() {
    let out = solve(&valid(), &[]);
    assert_eq!(numbers(&out["qdot_v"]).len(), 3);
}

#[test]
fn solve_refuses_malformed_json() {
    refused_input(r#"{"n": 3, "tasks": ["#, &["stdin", "line 1"]);
    refused_input("", &["stdin"]);
    refused_input(&format!("{} trailing", valid()), &["stdin", "trailing"]);
}

#[test]
fn solve_refuses_a_row_of_the_wrong_length_naming_task_and_row() {
    let mut input = valid();
    input["tasks"][1]["A"] = json!([[1, 1]]);
    refused_input(&input.to_string(), &["'posture'", "tasks[1]", "A row 0", "2 entries", "n = 3"]);
}

#[test]
fn solve_refuses_a_lambda_length_mismatch_naming_the_task() {
    let mut input = valid();
    input["tasks"][0]["lambda"] = json!([0.1]);
    refused_input(&input.to_string(), &["'reach'", "tasks[0]", "lambda", "1 entries", "2 rows"]);
}

#[test]
fn solve_refuses_priority_zero_naming_the_task() {
    let mut input = valid();
    input["tasks"][1]["priority"] = json!(0);
    refused_input(&input.to_string(), &["'posture'", "priority 0"]);
}

#[test]
fn solve_refuses_an_unknown_method_naming_it() {
    let mut input = valid();
    input["method"] = json!("eq28");
    refused_input(&input.to_string(), &["method", "'eq28'", "eq26", "eq27"]);
}

#[test]
fn solve_refuses_unknown_fields_naming_them() {
    let mut input = valid();
    input["gains"] = json!(1.0);
    refused_input(&input.to_string(), &["unknown field `gains`"]);
    let mut input = valid();
    input["tasks"][1]["gain"] = json!(2.0);
    let id = input["tasks"][1]["id"].as_str().unwrap().to_owned();
    refused_input(&input.to_string(), &["unknown field `gain`", &format!("task '{id}' (tasks[1])")]);
}

#[test]
fn solve_refuses_a_nan_literal_saying_json_has_none() {
    let text = valid().to_string().replace("0.2", "NaN");
    assert!(text.contains("NaN"));
    refused_input(&text, &["stdin", "NaN", "finite"]);
    let text = valid().to_string().replace("0.2", "Infinity");
    refused_input(&text, &["Infinity", "finite"]);
}

#[test]
fn solve_refuses_negative_damping() {
    let mut input = valid();
    input["damping"] = json!(-0.5);
    refused_input(&input.to_string(), &["damping", "-0.5"]);
    input["damping"] = json!(0.05);
    solve(&input, &[]);
}

#[test]
fn solve_refuses_a_locked_joint_out_of_range() {
    let mut input = valid();
    input["locked_joints"] = json!([0, 3]);
    refused_input(&input.to_string(), &["locked_joints", "joint 3", "n = 3"]);
}

#[test]
fn solve_refuses_a_missing_file_naming_it() {
    let path = std::env::temp_dir().join(format!("strata-cli-test-{}-does-not-exist.json", std::process::id()));
    let path = path.to_str().unwrap();
    refused(&["solve", path], None, &[path]);
}

#[test]
fn solve_refuses_an_empty_stack_and_duplicate_ids() {
    let mut input = valid();
    input["tasks"] = json!([]);
    refused_input(&input.to_string(), &["tasks", "empty"]);
    let mut input = valid();
    input["tasks"][1]["id"] = json!("reach");
    refused_input(&input.to_string(), &["'reach'", "tasks[1]", "id"]);
    let mut input = valid();
    input["n"] = json!(0);
    refused_input(&input.to_string(), &["n must be at least 1"]);
}

// ---------------------------------------------------------------------------------------
// strata kin

fn q_arg(q: &[f64]) -> String {
    q.iter().map(|x| format!("{x:?}")).collect::<Vec<_>>().join(",")
}

fn kin(q: &[f64], extra: &[&str]) -> Value {
    let q = q_arg(q);
    let mut args = vec!["kin", "--q", &q];
    args.extend_from_slice(extra);
    ok_json(&args, None)
}

/// Standard DH of the LWR: T_i = Rz(θ_i) Tz(d_i) Tx(a_i) Rx(α_i), a = 0, θ = q; the first
/// `links` transforms.
fn dh(q: &[f64], links: usize) -> Matrix4<f64> {
    use std::f64::consts::FRAC_PI_2 as P;
    let d = [0.3105, 0.0, 0.4, 0.0, 0.39, 0.0, 0.078];
    let alpha = [P, -P, -P, P, P, -P, 0.0];
    (0..links).fold(Matrix4::identity(), |t, i| {
        let (ct, st, ca, sa) = (q[i].cos(), q[i].sin(), alpha[i].cos(), alpha[i].sin());
        #[rustfmt::skip]
        let link = Matrix4::new(
            ct, -st * ca,  st * sa, 0.0,
            st,  ct * ca, -ct * sa, 0.0,
            0.0,      sa,       ca, d[i],
            0.0,     0.0,      0.0, 1.0,
        );
        t * link
    })
}

fn pose4(out: &Value) -> Matrix4<f64> {
    let m = matrix(&out["pose"]);
    assert_eq!(m.shape(), (4, 4), "pose is 4×4");
    Matrix4::from_fn(|r, c| m[(r, c)])
}

fn lwr_limits() -> [f64; 7] {
    let deg = std::f64::consts::PI / 180.0;
    [170.0 * deg, 120.0 * deg, 170.0 * deg, 120.0 * deg, 170.0 * deg, 120.0 * deg, 170.0 * deg]
}

fn random_q(rng: &mut Rng) -> Vec<f64> {
    lwr_limits().iter().map(|l| rng.uniform(-l + 0.1, l - 0.1)).collect()
}

fn assert_is_a_pose(t: &Matrix4<f64>) {
    assert_eq!([t[(3, 0)], t[(3, 1)], t[(3, 2)], t[(3, 3)]], [0.0, 0.0, 0.0, 1.0], "bottom row of {t}");
    let r: Matrix3<f64> = t.fixed_view::<3, 3>(0, 0).into_owned();
    assert!((r.transpose() * r - Matrix3::identity()).abs().max() < 1e-12, "rotation not orthonormal: {r}");
    assert!((r.determinant() - 1.0).abs() < 1e-12, "rotation is a reflection: {r}");
}

#[test]
fn kin_default_robot_output_has_the_contract_shapes() {
    let out = kin(&[0.3, -0.5, 0.2, 1.0, -0.4, 0.7, 0.1], &[]);
    let names: Vec<&str> = out["joint_names"].as_array().unwrap().iter().map(|v| v.as_str().unwrap()).collect();
    assert_eq!(names, (1..=7).map(|i| format!("lwr_joint_{i}")).collect::<Vec<_>>());
    assert_is_a_pose(&pose4(&out));
    assert_eq!(matrix(&out["jacobian"]).shape(), (6, 7));
    assert_eq!(numbers(&out["gravity"]).len(), 7);
    let keys: Vec<&String> = out.as_object().unwrap().keys().collect();
    assert_eq!(keys.len(), 4, "exactly joint_names, pose, jacobian, gravity: {keys:?}");
}

#[test]
fn kin_at_zero_puts_the_tool_at_1_1785_and_needs_no_gravity_torque() {
    let out = kin(&[0.0; 7], &[]);
    let t = pose4(&out);
    assert_is_a_pose(&t);
    let p = [t[(0, 3)], t[(1, 3)], t[(2, 3)]];
    assert!((p[0]).abs() < 1e-12 && p[1].abs() < 1e-12 && (p[2] - 1.1785).abs() < 1e-12, "tool at {p:?}");
    assert!((t.fixed_view::<3, 3>(0, 0) - Matrix3::identity()).abs().max() < 1e-12, "frames aligned at q = 0");
    let g = numbers(&out["gravity"]);
    assert!(g.iter().all(|x| x.abs() < 1e-9), "upright arm: g = {g:?}");
    // Bending the shoulder does need torque, on joint 2 above all.
    let g = numbers(&kin(&[0.0, 0.8, 0.0, 0.0, 0.0, 0.0, 0.0], &[])["gravity"]);
    assert!(g[1].abs() > 10.0, "bent shoulder: g = {g:?}");
}

#[test]
fn kin_pose_equals_the_standard_dh_model() {
    let mut rng = Rng(20);
    for _ in 0..10 {
        let q = random_q(&mut rng);
        let t = pose4(&kin(&q, &[]));
        assert_is_a_pose(&t);
        let diff = (t - dh(&q, 7)).abs().max();
        assert!(diff < 1e-12, "pose differs from DH by {diff:e} at q = {q:?}");
    }
}

#[test]
fn kin_jacobian_matches_finite_differences_of_kin_poses() {
    let mut rng = Rng(21);
    let h = 1e-6;
    for _ in 0..2 {
        let q = random_q(&mut rng);
        let out = kin(&q, &[]);
        let jac = matrix(&out["jacobian"]);
        for j in 0..7 {
            let mut plus = q.clone();
            let mut minus = q.clone();
            plus[j] += h;
            minus[j] -= h;
            let (tp, tm) = (pose4(&kin(&plus, &[])), pose4(&kin(&minus, &[])));
            for r in 0..3 {
                let fd = (tp[(r, 3)] - tm[(r, 3)]) / (2.0 * h);
                assert!((jac[(r, j)] - fd).abs() < 1e-7, "J[{r}][{j}] = {} vs FD {fd}", jac[(r, j)]);
            }
            // Angular rows: ω× = Ṙ Rᵀ.
            let rot = |t: &Matrix4<f64>| -> Matrix3<f64> { t.fixed_view::<3, 3>(0, 0).into_owned() };
            let w = (rot(&tp) - rot(&tm)) / (2.0 * h) * rot(&pose4(&out)).transpose();
            let omega = [w[(2, 1)], w[(0, 2)], w[(1, 0)]];
            for r in 0..3 {
                assert!((jac[(r + 3, j)] - omega[r]).abs() < 1e-7, "J[{}][{j}] = {} vs FD {}", r + 3, jac[(r + 3, j)], omega[r]);
            }
        }
    }
}

#[test]
fn kin_tip_link_4_has_zero_columns_5_to_7_and_the_whole_robots_gravity() {
    let mut rng = Rng(22);
    let q = random_q(&mut rng);
    let tool = kin(&q, &[]);
    let elbow = kin(&q, &["--tip", "lwr_link_4"]);
    let jac = matrix(&elbow["jacobian"]);
    assert_eq!(jac.shape(), (6, 7));
    assert!(jac.columns(4, 3).iter().all(|&x| x == 0.0), "joints 5–7 do not move link 4: {jac}");
    assert!(jac.columns(0, 4).iter().any(|&x| x.abs() > 0.1));
    // Link 4's frame is DH frame 4 (the URDF's link frames sit on the DH frames).
    let diff = (pose4(&elbow) - dh(&q, 4)).abs().max();
    assert!(diff < 1e-12, "link 4 pose differs from DH frame 4 by {diff:e}");
    // The robot is the same: same joints, same gravity torques.
    assert_eq!(elbow["joint_names"], tool["joint_names"]);
    assert_eq!(elbow["gravity"], tool["gravity"]);
}

/// A planar 2-link arm in the x-z plane: joints about −y (positive q lifts the link),
/// the shoulder 0.5 m above the base, links 0.7 m and 0.5 m with COMs at 0.35 m and
/// 0.25 m (2 kg and 1.5 kg), a massless hand at the end, and a camera on its own branch.
const PLANAR: &str = r#"<?xml version="1.0"?>
<robot name="planar2">
  <link name="base">
    <inertial><origin xyz="0 0 0.1"/><mass value="5.0"/><inertia ixx="0.1" ixy="0" ixz="0" iyy="0.1" iyz="0" izz="0.1"/></inertial>
  </link>
  <joint name="shoulder" type="revolute">
    <parent link="base"/><child link="upper"/>
    <origin xyz="0 0 0.5" rpy="0 0 0"/><axis xyz="0 -1 0"/>
    <limit lower="-3" upper="3" effort="50" velocity="2"/>
  </joint>
  <link name="upper">
    <inertial><origin xyz="0.35 0 0"/><mass value="2.0"/><inertia ixx="0.01" ixy="0" ixz="0" iyy="0.08" iyz="0" izz="0.08"/></inertial>
  </link>
  <joint name="elbow" type="revolute">
    <parent link="upper"/><child link="fore"/>
    <origin xyz="0.7 0 0" rpy="0 0 0"/><axis xyz="0 -1 0"/>
    <limit lower="-3" upper="3" effort="30" velocity="2"/>
  </joint>
  <link name="fore">
    <inertial><origin xyz="0.25 0 0"/><mass value="1.5"/><inertia ixx="0.01" ixy="0" ixz="0" iyy="0.03" iyz="0" izz="0.03"/></inertial>
  </link>
  <joint name="wrist_mount" type="fixed">
    <parent link="fore"/><child link="hand"/>
    <origin xyz="0.5 0 0" rpy="0 0 0"/>
  </joint>
  <link name="hand"/>
  <joint name="pan" type="revolute">
    <parent link="base"/><child link="camera"/>
    <origin xyz="0.1 0 0.2" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-1" upper="1" effort="1" velocity="1"/>
  </joint>
  <link name="camera"/>
</robot>
"#;

#[test]
fn kin_urdf_planar_arm_matches_its_hand_derived_kinematics_and_gravity() {
    let urdf = TempFile::new("planar.urdf", PLANAR);
    let (l1, l2, c1, c2, m1, m2, g) = (0.7, 0.5, 0.35, 0.25, 2.0, 1.5, 9.81);
    for (q1, q2) in [(0.0, 0.0), (0.4, -0.9), (-1.2, 2.0), (2.5, 0.3)] {
        let out = kin(&[q1, q2], &["--urdf", urdf.path()]);
        assert_eq!(out["joint_names"], json!(["shoulder", "elbow"]));
        let (s1, k1, s12, k12) = (f64::sin(q1), f64::cos(q1), f64::sin(q1 + q2), f64::cos(q1 + q2));
        #[rustfmt::skip]
        let expected = Matrix4::new(
            k12, 0.0, -s12, l1 * k1 + l2 * k12,
            0.0, 1.0,  0.0, 0.0,
            s12, 0.0,  k12, 0.5 + l1 * s1 + l2 * s12,
            0.0, 0.0,  0.0, 1.0,
        );
        let t = pose4(&out);
        assert!((t - expected).abs().max() < 1e-12, "hand pose at ({q1}, {q2}): {t} vs {expected}");
        #[rustfmt::skip]
        let jac = DMatrix::from_row_slice(6, 2, &[
            -l1 * s1 - l2 * s12, -l2 * s12,
            0.0, 0.0,
            l1 * k1 + l2 * k12, l2 * k12,
            0.0, 0.0,
            -1.0, -1.0,
            0.0, 0.0,
        ]);
        let ours = matrix(&out["jacobian"]);
        assert!((&ours - &jac).abs().max() < 1e-12, "J at ({q1}, {q2}): {ours} vs {jac}");
        // τ = g Σ m ∂z_com/∂q: hold both links up; the base's mass does not count.
        let tau1 = g * (m1 * c1 * k1 + m2 * (l1 * k1 + c2 * k12));
        let tau2 = g * m2 * c2 * k12;
        let ours = numbers(&out["gravity"]);
        assert!((ours[0] - tau1).abs() < 1e-12 && (ours[1] - tau2).abs() < 1e-12, "g at ({q1}, {q2}): {ours:?} vs [{tau1}, {tau2}]");
    }
    // --tip on the chain: the upper link's frame, the same two joints and gravity.
    let (q1, q2) = (0.6, -0.3);
    let whole = kin(&[q1, q2], &["--urdf", urdf.path()]);
    let upper = kin(&[q1, q2], &["--urdf", urdf.path(), "--tip", "upper"]);
    let t = pose4(&upper);
    assert!((t[(0, 3)]).abs() < 1e-12 && (t[(2, 3)] - 0.5).abs() < 1e-12 && (t[(0, 0)] - q1.cos()).abs() < 1e-12);
    let jac = matrix(&upper["jacobian"]);
    assert_eq!(jac.shape(), (6, 2));
    assert!(jac.column(1).iter().all(|&x| x == 0.0), "the elbow does not move the upper link");
    assert_eq!(upper["gravity"], whole["gravity"]);
    // --tip on another branch: that branch's chain (one joint, the pan).
    let camera = kin(&[0.5], &["--urdf", urdf.path(), "--tip", "camera"]);
    assert_eq!(camera["joint_names"], json!(["pan"]));
    let t = pose4(&camera);
    assert!((t[(0, 3)] - 0.1).abs() < 1e-12 && (t[(2, 3)] - 0.2).abs() < 1e-12 && (t[(1, 0)] - 0.5f64.sin()).abs() < 1e-12);
}

#[test]
fn kin_refuses_the_wrong_number_of_joint_values() {
    refused(&["kin", "--q", "0,0,0"], None, &["--q", "3 entries", "7 joints"]);
    refused(&["kin", "--q", "0,0,0,0,0,0,0,0"], None, &["--q", "8 entries", "7 joints"]);
    let urdf = TempFile::new("planar-count.urdf", PLANAR);
    refused(&["kin", "--urdf", urdf.path(), "--q", "0,0,0,0,0,0,0"], None, &["7 entries", "2 joints"]);
}

#[test]
fn kin_refuses_a_non_number_in_q_naming_the_entry() {
    refused(&["kin", "--q", "0,0,abc,0,0,0,0"], None, &["--q", "entry 3", "'abc'", "not a number"]);
    refused(&["kin", "--q", "0,0,0,NaN,0,0,0"], None, &["--q", "entry 4", "finite"]);
    refused(&["kin", "--q", "0,0,0,0,inf,0,0"], None, &["--q", "entry 5", "finite"]);
    refused(&["kin", "--q", "0,,0,0,0,0,0"], None, &["--q", "entry 2"]);
}

#[test]
fn kin_refuses_an_unknown_tip_naming_it() {
    refused(&["kin", "--tip", "no_such_link", "--q", "0,0,0,0,0,0,0"], None, &["no link named 'no_such_link'"]);
    let urdf = TempFile::new("planar-tip.urdf", PLANAR);
    refused(&["kin", "--urdf", urdf.path(), "--tip", "gripper", "--q", "0,0"], None, &[urdf.path(), "'gripper'"]);
}

#[test]
fn kin_refuses_a_missing_or_broken_urdf_naming_the_file() {
    let path = std::env::temp_dir().join(format!("strata-cli-test-{}-missing.urdf", std::process::id()));
    let path = path.to_str().unwrap();
    refused(&["kin", "--urdf", path, "--q", "0,0"], None, &[path]);
    let broken = TempFile::new("broken.urdf", "<robot name='x'><link name='a'/></robot");
    refused(&["kin", "--urdf", broken.path(), "--q", "0"], None, &[broken.path(), "does not parse"]);
}

#[test]
fn solve_refuses_numbers_too_large_to_decompose_naming_the_task() {
    let mut input = valid();
    input["tasks"][0]["A"][0][0] = json!(1e200);
    let id = input["tasks"][0]["id"].as_str().unwrap().to_owned();
    refused_input(&input.to_string(), &[&format!("task '{id}' (tasks[0])"), "A holds 1e200"]);
}

#[test]
fn solve_adds_the_non_finite_hint_only_where_parsing_stopped_at_one() {
    // A trailing comma in a task whose id contains "inf" is a plain syntax error.
    let text = r#"{"n":2,"tasks":[{"id":"info","priority":1,"A":[[1,1]],"lambda":[1],}]}"#;
    let stderr = refused_input(text, &["trailing comma"]);
    assert!(!stderr.contains("NaN"), "{stderr}");
}

#[test]
fn scheduling_options_refuse_bad_values_before_touching_the_network() {
    for (role, option, value, needle) in [
        ("combiner", "--rt-priority", "0", "0"),
        ("task", "--rt-priority", "100", "100"),
        ("router", "--rt-priority", "0", "0"),
        ("lwr-sim", "--cpus", "2-1", "backwards"),
        ("router", "--cpus", "x", "\"x\" is not a CPU index"),
        ("run", "--cpus", "1,a", "\"a\" is not a CPU index"),
    ] {
        let mut args = vec![role, option, value];
        if role == "run" {
            args.push("deploy/surface_tracking.toml");
        }
        let run = strata(&args, None);
        assert_eq!(run.code, Some(2), "strata {args:?}: {}", run.stderr);
        assert!(run.stderr.contains(option) && run.stderr.contains(needle), "strata {args:?}: {}", run.stderr);
    }
}

#[test]
fn rt_priority_and_cpus_reach_every_thread_of_the_process_or_fail_with_the_reason() {
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let mut child = Command::new(env!("CARGO_BIN_EXE_strata"))
        .args(["router", "--listen", &endpoint, "--rt-priority", "7", "--cpus", "0"])
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(10);
    while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
        if let Some(status) = child.try_wait().unwrap() {
            // An unprivileged machine: exit 1, and the reason.
            let mut err = String::new();
            std::io::Read::read_to_string(child.stderr.as_mut().unwrap(), &mut err).unwrap();
            assert_eq!(status.code(), Some(1), "{err}");
            assert!(err.contains("--rt-priority 7") && err.contains("CAP_SYS_NICE"), "{err}");
            return;
        }
        assert!(std::time::Instant::now() < deadline, "the router did not come up");
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    let pid = child.id();
    let threads: Vec<_> = std::fs::read_dir(format!("/proc/{pid}/task")).unwrap().flatten().collect();
    assert!(threads.len() > 2, "zenoh runs its own threads");
    for t in &threads {
        let stat = std::fs::read_to_string(t.path().join("stat")).unwrap();
        let comm_end = stat.rfind(')').unwrap();
        let fields: Vec<&str> = stat[comm_end + 2..].split(' ').collect();
        // After "pid (comm) ": field 3 is fields[0]; rt_priority is field 40, policy 41.
        let (rt_priority, policy) = (fields[40 - 3], fields[41 - 3]);
        let name = std::fs::read_to_string(t.path().join("comm")).unwrap();
        let status = std::fs::read_to_string(t.path().join("status")).unwrap();
        let cpus = status.lines().find_map(|l| l.strip_prefix("Cpus_allowed_list:")).unwrap().trim().to_owned();
        if name.trim() == "ctrl-c" {
            continue; // the signal thread is created before the switch, on purpose
        }
        assert_eq!((policy, rt_priority), ("1", "7"), "thread {} runs SCHED_FIFO at 7", name.trim());
        assert_eq!(cpus, "0", "thread {} is pinned to CPU 0", name.trim());
    }
    child.kill().unwrap();
    child.wait().unwrap();
}

/// `(policy, rt_priority)` of every thread of `pid` by its name (Linux /proc).
fn thread_scheduling(pid: u32) -> Vec<(u32, String, String, String)> {
    let threads: Vec<_> = std::fs::read_dir(format!("/proc/{pid}/task")).unwrap().flatten().collect();
    threads
        .iter()
        .filter_map(|t| {
            let tid = t.file_name().to_str()?.parse().ok()?;
            let stat = std::fs::read_to_string(t.path().join("stat")).ok()?;
            let comm_end = stat.rfind(')')?;
            let fields: Vec<&str> = stat[comm_end + 2..].split(' ').collect();
            let name = std::fs::read_to_string(t.path().join("comm")).ok()?.trim().to_owned();
            // After "pid (comm) ": field 3 is fields[0]; rt_priority is field 40, policy 41.
            Some((tid, name, fields[41 - 3].to_owned(), fields[40 - 3].to_owned()))
        })
        .collect()
}

/// Under `--rt-priority P` the simulated hardware's tick thread (the main thread: it puts
/// State and steps) runs at SCHED_FIFO P + 1 and zenoh's threads at P, so that a tick's
/// wake-up preempts the answerers at P, and its physics step at P − 1, so that the answer
/// preempts the step (docs/ARCHITECTURE.md §8).
#[test]
fn the_simulated_hardwares_tick_thread_runs_one_priority_above_its_zenoh_threads_and_its_physics_one_below() {
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let mut router = Command::new(env!("CARGO_BIN_EXE_strata"))
        .args(["router", "--listen", &endpoint])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let log = std::env::temp_dir().join(format!("strata-cli-tick-priority-{}.log", std::process::id()));
    let mut sim = Command::new(env!("CARGO_BIN_EXE_strata"))
        .args(["lwr-sim", "--connect", &endpoint, "--rt-priority", "7", "--duration", "30"])
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(&log).unwrap())
        .spawn()
        .unwrap();
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(20);
    let text = loop {
        let text = std::fs::read_to_string(&log).unwrap_or_default();
        if let Some(status) = sim.try_wait().unwrap() {
            // An unprivileged machine: exit 1, and the reason.
            assert_eq!(status.code(), Some(1), "{text}");
            assert!(text.contains("--rt-priority 7") && text.contains("CAP_SYS_NICE"), "{text}");
            router.kill().unwrap();
            router.wait().unwrap();
            return;
        }
        if text.contains("realtime at") {
            break text;
        }
        assert!(std::time::Instant::now() < deadline, "lwr-sim did not start: {text}");
        std::thread::sleep(std::time::Duration::from_millis(20));
    };
    // A priority limit that allows 7 but not 8 leaves the tick at 7, said in the log.
    let tick_at = if text.contains("the tick thread stays at SCHED_FIFO 7 with zenoh's: 8 was refused") {
        "7"
    } else {
        assert!(text.contains("the tick thread runs at SCHED_FIFO 8, zenoh's at 7"), "{text}");
        "8"
    };
    assert!(text.contains("its physics step runs at SCHED_FIFO 6, below the answer to each State"), "{text}");
    let pid = sim.id();
    // The main thread sampled every 0.5 ms for 1 s (a 500 Hz tick, its physics ≈ 5–10 % of
    // it): at the tick's priority, or at the physics' while it steps, and both seen.
    let mut seen = std::collections::BTreeMap::new();
    for _ in 0..2000 {
        let main = thread_scheduling(pid).into_iter().find(|t| t.0 == pid).expect("the main thread");
        *seen.entry((main.2, main.3)).or_insert(0) += 1;
        std::thread::sleep(std::time::Duration::from_micros(500));
    }
    let at = |priority: &str| seen.get(&("1".to_owned(), priority.to_owned())).copied().unwrap_or(0);
    assert_eq!(at(tick_at) + at("6"), seen.values().sum::<i32>(), "the tick thread runs SCHED_FIFO at {tick_at} or 6 only: {seen:?}");
    assert!(at(tick_at) > 0 && at("6") > 0, "both the tick's and the physics' priority seen: {seen:?}");
    let threads = thread_scheduling(pid);
    let zenoh: Vec<_> = threads.iter().filter(|t| t.0 != pid && t.1 != "ctrl-c").collect();
    assert!(!zenoh.is_empty(), "zenoh runs threads of its own");
    for t in zenoh {
        assert_eq!((t.2.as_str(), t.3.as_str()), ("1", "7"), "thread {} runs SCHED_FIFO at 7", t.1);
    }
    sim.kill().unwrap();
    sim.wait().unwrap();
    router.kill().unwrap();
    router.wait().unwrap();
}
