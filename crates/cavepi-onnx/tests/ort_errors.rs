//! The onnxruntime backend's typed errors: missing, corrupt, empty and truncated files and
//! contract-breaking models (built here as one-Conv ONNX protobufs), a wrong input length, an
//! execution provider the library lacks, and, in child processes (onnxruntime is loaded once
//! per process), a library that cannot be found or loaded.
//!
//! These need the onnxruntime library (a peer): where it cannot be found they FAIL with the
//! reason (see tests/ort_fixtures.rs).

use std::path::{Path, PathBuf};
use std::process::Command;

use cavepi_onnx::{find_onnxruntime, Error, OrtOptions, OrtSegmenter, Provider, Segmenter, SegmenterConfig};
use prost::Message as _;
use tract_onnx::pb;

mod ort_peer;

fn tmp(name: &str) -> PathBuf {
    std::env::temp_dir().join(format!("cavepi-ort-test-{}-{name}", std::process::id()))
}

fn write(name: &str, bytes: &[u8]) -> PathBuf {
    let p = tmp(name);
    std::fs::write(&p, bytes).expect("write temp file");
    p
}

fn tiny() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/deeplabv3_mnv3l_w025_tiny.onnx")
}

fn cfg1() -> SegmenterConfig {
    SegmenterConfig { threads: Some(1), ..Default::default() }
}

fn load(p: &Path) -> Result<OrtSegmenter, Error> {
    ort_peer::ensure();
    let r = OrtSegmenter::load_with(p, cfg1(), OrtOptions::default());
    if let Err(e @ Error::OnnxRuntimeLibrary { .. }) = &r {
        panic!("FAIL: the onnxruntime backend cannot run: {e}");
    }
    r
}

fn dim(d: &str) -> pb::tensor_shape_proto::Dimension {
    use pb::tensor_shape_proto::{dimension::Value, Dimension};
    let value = match d.parse::<i64>() {
        Ok(n) => Value::DimValue(n),
        Err(_) => Value::DimParam(d.into()),
    };
    Dimension { value: Some(value), ..Default::default() }
}

fn value_info(name: &str, dims: &[&str]) -> pb::ValueInfoProto {
    cavepi_onnx::models::value_info_dims(name, dims.iter().map(|d| dim(d)).collect())
}

fn ints(name: &str, v: &[i64]) -> pb::AttributeProto {
    pb::AttributeProto { name: name.into(), r#type: 7, ints: v.to_vec(), ..Default::default() }
}

/// `x: 1 x cin x H x W` -> Conv(w: cout x cin x k x k, pad p) -> `y`, with the given dims
/// (numbers or symbols) declared on `x` and `y`.
fn conv_model(cin: i64, cout: i64, k: i64, p: i64, x_dims: &[&str], y_dims: &[&str]) -> Vec<u8> {
    let n = (cout * cin * k * k) as usize;
    let w: Vec<u8> = (0..n).flat_map(|i| (i as f32 * 0.01 - 0.3).to_le_bytes()).collect();
    let node = pb::NodeProto {
        name: "conv".into(),
        op_type: "Conv".into(),
        input: vec!["x".into(), "w".into()],
        output: vec!["y".into()],
        attribute: vec![ints("kernel_shape", &[k, k]), ints("pads", &[p; 4]), ints("strides", &[1, 1])],
        ..Default::default()
    };
    pb::ModelProto {
        ir_version: 8,
        opset_import: vec![pb::OperatorSetIdProto { domain: String::new(), version: 17 }],
        graph: Some(pb::GraphProto {
            name: "g".into(),
            node: vec![node],
            initializer: vec![pb::TensorProto {
                name: "w".into(),
                dims: vec![cout, cin, k, k],
                data_type: 1,
                raw_data: w,
                ..Default::default()
            }],
            input: vec![value_info("x", x_dims)],
            output: vec![value_info("y", y_dims)],
            ..Default::default()
        }),
        ..Default::default()
    }
    .encode_to_vec()
}

#[test]
#[ignore = "peer: the onnxruntime library (Python package); the test script runs it with --release -- --include-ignored"]
fn missing_file_is_io_error_naming_it() {
    let p = tmp("does-not-exist.onnx");
    let e = load(&p).unwrap_err();
    assert!(matches!(&e, Error::Io { path, .. } if path == &p), "{e:?}");
    assert!(e.to_string().contains("does-not-exist.onnx"), "{e}");
}

#[test]
#[ignore = "peer: the onnxruntime library (Python package); the test script runs it with --release -- --include-ignored"]
fn corrupt_empty_and_truncated_files_are_errors_not_panics() {
    let p = write("garbage.onnx", b"this is not a protobuf \xff\xff\xff\xff");
    let e = load(&p).unwrap_err();
    println!("{e}");
    assert!(matches!(e, Error::Decode { .. }), "{e:?}");

    let p = write("empty.onnx", b"");
    let e = load(&p).unwrap_err();
    println!("{e}");
    assert!(matches!(&e, Error::Contract { what, .. } if what.contains("no graph")), "{e:?}");

    let bytes = std::fs::read(tiny()).expect("fixture");
    for cut in [10, 1000, bytes.len() / 2, bytes.len() - 3] {
        let p = write(&format!("cut{cut}.onnx"), &bytes[..cut]);
        let e = load(&p).unwrap_err();
        println!("cut at {cut}: {e}");
        assert!(matches!(e, Error::Decode { .. } | Error::OnnxRuntime { .. } | Error::Contract { .. }), "{e:?}");
        assert!(e.to_string().contains(&format!("cut{cut}.onnx")), "{e}");
        let _ = std::fs::remove_file(p);
    }
}

#[test]
#[ignore = "peer: the onnxruntime library (Python package); the test script runs it with --release -- --include-ignored"]
fn contract_errors_match_the_tract_backend() {
    let case = |name: &str, bytes: Vec<u8>| {
        let e = load(&write(name, &bytes)).unwrap_err();
        println!("{name}: {e}");
        e
    };
    let e = case("in4.onnx", conv_model(4, 2, 1, 0, &["1", "4", "8", "8"], &["1", "2", "8", "8"]));
    assert!(matches!(&e, Error::Contract { what, .. } if what.contains("3 channels")), "{e:?}");
    let e = case("out3.onnx", conv_model(3, 3, 1, 0, &["1", "3", "8", "8"], &["1", "3", "8", "8"]));
    assert!(matches!(&e, Error::Contract { what, .. } if what.contains("output")), "{e:?}");
    // Output smaller than the input (3x3, no padding), declared honestly ...
    let e = case("shrink.onnx", conv_model(3, 2, 3, 0, &["1", "3", "8", "8"], &["1", "2", "6", "6"]));
    assert!(matches!(&e, Error::Contract { what, .. } if what.contains("1x2x8x8")), "{e:?}");
    // ... or left symbolic: the run on zeros at load catches it.
    let e = case("shrink-sym.onnx", conv_model(3, 2, 3, 0, &["1", "3", "8", "8"], &["1", "2", "oh", "ow"]));
    assert!(
        matches!(&e, Error::Contract { what, .. } if what.contains("1x2x6x6") && what.contains("1x2x8x8")),
        "{e:?}"
    );
    let e = case("batch2.onnx", conv_model(3, 2, 1, 0, &["2", "3", "8", "8"], &["2", "2", "8", "8"]));
    assert!(matches!(&e, Error::Contract { what, .. } if what.contains("batch")), "{e:?}");

    // A correct one loads and runs; a wrong input length is a typed error.
    let s = load(&write("ok.onnx", &conv_model(3, 2, 1, 0, &["1", "3", "8", "8"], &["1", "2", "8", "8"]))).unwrap();
    assert_eq!(s.input_hw(), [8, 8]);
    assert_eq!(s.infer_logits(&[0.5; 3 * 64]).unwrap().len(), 2 * 64);
    match s.infer_logits(&[0.0; 5]) {
        Err(e @ Error::InputLength { expected: 192, got: 5, .. }) => println!("{e}"),
        other => panic!("{other:?}"),
    }
}

#[test]
#[ignore = "peer: the onnxruntime library (Python package); the test script runs it with --release -- --include-ignored"]
fn symbolic_input_size_needs_input_hw() {
    let p = write("sym.onnx", &conv_model(3, 2, 3, 1, &["n", "3", "h", "w"], &["n", "2", "h", "w"]));
    let e = load(&p).unwrap_err();
    println!("{e}");
    assert!(matches!(&e, Error::Contract { what, .. } if what.contains("input_hw")), "{e:?}");
    let cfg = SegmenterConfig { input_hw: Some([6, 10]), ..cfg1() };
    let s = OrtSegmenter::load_with(&p, cfg, OrtOptions::default()).expect("symbolic H, W fixed by input_hw");
    assert_eq!(s.input_hw(), [6, 10]);
    assert_eq!(s.infer_logits(&[0.25; 3 * 60]).unwrap().len(), 2 * 60);
    // A fixed size that disagrees with input_hw.
    let p = write("fixed.onnx", &conv_model(3, 2, 1, 0, &["1", "3", "8", "8"], &["1", "2", "8", "8"]));
    let e = OrtSegmenter::load_with(&p, SegmenterConfig { input_hw: Some([4, 4]), ..cfg1() }, OrtOptions::default())
        .unwrap_err();
    assert!(matches!(&e, Error::Contract { what, .. } if what.contains("8x8") && what.contains("4x4")), "{e:?}");
}

#[test]
#[ignore = "peer: the onnxruntime library (Python package); the test script runs it with --release -- --include-ignored"]
fn a_provider_the_library_lacks_is_a_clear_error() {
    ort_peer::ensure();
    let only_cuda = OrtOptions { providers: vec![Provider::Cuda], ..Default::default() };
    match OrtSegmenter::load_with(tiny(), cfg1(), only_cuda) {
        // a CUDA build of onnxruntime on a machine with a GPU
        Ok(s) => assert_eq!(s.provider(), Provider::Cuda),
        Err(e) => {
            println!("{e}");
            assert!(matches!(&e, Error::OnnxRuntime { message, .. } if message.contains("CUDA")), "{e:?}");
        }
    }
}

/// Which child case runs, and the good library for the cases that recover.
const CHILD: &str = "CAVEPI_ORT_TEST_CHILD";
const GOOD: &str = "CAVEPI_ORT_TEST_GOOD_DYLIB";

/// Run `case` in a fresh process of this test binary, with `env`: the process runs the test
/// `test` alone, which finds `CHILD` set and runs [`child_case`] instead of spawning again.
/// In the child (`CHILD` set) it runs the case itself.
fn in_child(test: &str, case: &str, env: &[(&str, &str)], clear_path: bool) {
    if let Ok(running) = std::env::var(CHILD) {
        assert_eq!(running, case, "child process of {test} started for another case");
        return child_case(case);
    }
    ort_peer::ensure();
    let good = find_onnxruntime().unwrap_or_else(|e| panic!("FAIL: the onnxruntime backend cannot run: {e}"));
    let mut cmd = Command::new(std::env::current_exe().expect("test binary"));
    cmd.args([test, "--exact", "--include-ignored", "--nocapture", "--test-threads=1"])
        .env(CHILD, case)
        .env(GOOD, &good)
        .env_remove("ORT_DYLIB_PATH");
    if clear_path {
        cmd.env("PATH", "");
    }
    for (k, v) in env {
        cmd.env(k, v);
    }
    let out = cmd.output().expect("spawn the child test process");
    let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    println!("--- child {case}:\n{text}");
    assert!(out.status.success(), "child case {case} failed");
    assert!(text.contains(&format!("CHILD {case} OK")), "child case {case} did not run");
    assert!(text.contains("1 passed"), "the child did not run {test}");
}

#[test]
#[ignore = "peer: the onnxruntime library (Python package); the test script runs it with --release -- --include-ignored"]
fn library_not_found_at_ort_dylib_path_is_a_clear_error_and_recoverable() {
    in_child(
        "library_not_found_at_ort_dylib_path_is_a_clear_error_and_recoverable",
        "missing",
        &[("ORT_DYLIB_PATH", "/nonexistent/libonnxruntime.so")],
        false,
    );
}

#[test]
#[ignore = "peer: the onnxruntime library (Python package); the test script runs it with --release -- --include-ignored"]
fn library_that_is_not_onnxruntime_is_a_clear_error() {
    let junk = write("libonnxruntime.so", b"not an ELF file");
    in_child(
        "library_that_is_not_onnxruntime_is_a_clear_error",
        "junk",
        &[("ORT_DYLIB_PATH", junk.to_str().unwrap())],
        false,
    );
}

#[test]
#[ignore = "peer: the onnxruntime library (Python package); the test script runs it with --release -- --include-ignored"]
fn no_python_with_onnxruntime_is_a_clear_error() {
    in_child(
        "no_python_with_onnxruntime_is_a_clear_error",
        "no-python",
        &[("CAVEPI_PYTHON", "/nonexistent/python")],
        true,
    );
}

#[test]
#[ignore = "peer: the onnxruntime library (Python package); the test script runs it with --release -- --include-ignored"]
fn a_second_library_in_one_process_is_refused() {
    in_child("a_second_library_in_one_process_is_refused", "second", &[], false);
}

/// The body of a child process (its environment comes from [`in_child`], not from `ort_peer`).
fn child_case(case: &str) {
    let good = PathBuf::from(std::env::var_os(GOOD).expect("good dylib"));
    let with_lib = |p: &Path| OrtOptions { dylib_path: Some(p.to_path_buf()), ..Default::default() };
    let expect_lib_error = |needles: &[&str]| {
        let e = OrtSegmenter::load_with(tiny(), cfg1(), OrtOptions::default()).unwrap_err();
        println!("{e}");
        assert!(matches!(e, Error::OnnxRuntimeLibrary { .. }), "{e:?}");
        for n in needles {
            assert!(e.to_string().contains(n), "{n:?} not in: {e}");
        }
    };
    match case {
        "missing" => {
            expect_lib_error(&[
                "ORT_DYLIB_PATH=/nonexistent/libonnxruntime.so",
                "is not a file",
                "pip install onnxruntime",
            ]);
            let e = find_onnxruntime().unwrap_err();
            assert!(e.to_string().contains("/nonexistent/libonnxruntime.so"), "{e}");
            // A failed load leaves nothing behind: an explicit good path still works.
            let s = OrtSegmenter::load_with(tiny(), cfg1(), with_lib(&good)).expect("load after a failed load");
            println!("{}", s.describe());
        }
        "junk" => expect_lib_error(&["cannot load", "libonnxruntime.so", "pip install onnxruntime"]),
        "no-python" => expect_lib_error(&["ORT_DYLIB_PATH is unset", "/nonexistent/python", "python3", "pip install"]),
        "second" => {
            let s = OrtSegmenter::load_with(tiny(), cfg1(), with_lib(&good)).expect("first load");
            let junk = write("second-libonnxruntime.so", b"junk");
            let e = OrtSegmenter::load_with(tiny(), cfg1(), with_lib(&junk)).unwrap_err();
            println!("{e}");
            assert!(matches!(&e, Error::OnnxRuntimeLibrary { what } if what.contains("already loaded")), "{e:?}");
            // The same library again, and the search, reuse the one loaded.
            let again = OrtSegmenter::load_with(tiny(), cfg1(), with_lib(&good)).expect("same library");
            assert_eq!(again.dylib_path(), s.dylib_path());
            let searched = OrtSegmenter::load_with(tiny(), cfg1(), OrtOptions::default()).expect("search");
            assert_eq!(searched.dylib_path(), s.dylib_path());
        }
        other => panic!("unknown child case {other}"),
    }
    println!("CHILD {case} OK");
}
