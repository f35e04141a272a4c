//! The README's commands work as written on a fresh clone. Every command line of its `sh`
//! blocks is one of three kinds, and a line of none of them fails this test:
//! - **run here**: with the real binary, in an empty folder, in the README's order (so the
//!   flight `dataset render` writes is there for `eval`); it must exit 0;
//! - **a server started here**: `demo` and `run`, with their ports changed to free ones and
//!   `--state` to a temporary folder (tests bind port 0); it must say it is up and, for the
//!   demo, serve a map with keyframes; then it is killed;
//! - **covered elsewhere**: it needs files of the repository, a second machine or a
//!   running system (`router`, `service ...`, `deploy acl`, `replay`), and names the test
//!   that runs it; that test must exist.

mod common;

use std::path::Path;
use std::time::Duration;

/// Lines run by another test: (how the line starts, test file, test function).
const COVERED: &[(&str, &str, &str)] = &[
    ("cargo test", "", "(this suite itself)"),
    (
        "terrainmesh replay flights/procedural --map field",
        "tests/delivery.rs",
        "overloaded_keyframes_are_retried_by_the_replay_client_until_delivered",
    ),
    (
        "terrainmesh router ",
        "tests/faults.rs",
        "separate_processes_lose_nothing_acknowledged_through_kill_9_and_a_full_disk",
    ),
    (
        "terrainmesh service ",
        "tests/faults.rs",
        "separate_processes_lose_nothing_acknowledged_through_kill_9_and_a_full_disk",
    ),
    (
        "terrainmesh deploy acl ",
        "tests/secure_system.rs",
        "the_readme_security_recipe_runs_from_where_the_folder_is",
    ),
    (
        "terrainmesh run --secure ",
        "tests/secure_system.rs",
        "the_readme_security_recipe_runs_from_where_the_folder_is",
    ),
    (
        "terrainmesh replay flights/procedural --map deploy",
        "tests/secure_system.rs",
        "the_readme_security_recipe_runs_from_where_the_folder_is",
    ),
];

/// A command that finishes may take this long (the micro-benchmarks are the slowest).
const LIMIT: Duration = Duration::from_secs(600);

/// The command lines of the README's `sh` blocks: continuations joined, comments dropped.
fn readme_commands(readme: &str) -> Vec<String> {
    let mut out = Vec::new();
    let mut in_sh = false;
    let mut pending = String::new();
    for line in readme.lines() {
        if line.starts_with("```") {
            in_sh = line == "```sh";
            continue;
        }
        if !in_sh {
            continue;
        }
        let code = match line.find(" #") {
            Some(i) => &line[..i],
            None if line.trim_start().starts_with('#') => "",
            None => line,
        };
        let code = code.trim();
        if let Some(head) = code.strip_suffix('\\') {
            pending.push_str(head.trim());
            pending.push(' ');
            continue;
        }
        pending.push_str(code);
        if !pending.trim().is_empty() {
            out.push(pending.split_whitespace().collect::<Vec<_>>().join(" "));
        }
        pending.clear();
    }
    out
}

/// The arguments after `terrainmesh` (or `cargo run --release --`), if the line runs it.
fn terrainmesh_args(line: &str) -> Option<Vec<String>> {
    let rest = line
        .strip_prefix("terrainmesh ")
        .or_else(|| line.strip_prefix("cargo run --release -- "))?;
    Some(rest.split_whitespace().map(str::to_owned).collect())
}

/// `args` with the value of `flag` replaced (or the flag added).
fn with_flag(mut args: Vec<String>, flag: &str, value: &str) -> Vec<String> {
    match args.iter().position(|a| a == flag) {
        Some(i) if i + 1 < args.len() => args[i + 1] = value.to_owned(),
        _ => args.extend([flag.to_owned(), value.to_owned()]),
    }
    args
}

/// Starts a server, reads its stdout until a line contains `ready`; returns the line.
fn start_server(args: &[String], cwd: &Path, ready: &str) -> (std::process::Child, String) {
    let (mut child, rx) = common::spawn_with_lines(
        std::process::Command::new(env!("CARGO_BIN_EXE_terrainmesh"))
            .args(args)
            .current_dir(cwd)
            .stderr(std::process::Stdio::null()),
    );
    let mut said = Vec::new();
    loop {
        match rx.recv_timeout(common::TIMEOUT) {
            Ok(line) if line.contains(ready) => return (child, line),
            Ok(line) => said.push(line),
            Err(_) => {
                if let Err(e) = child.kill() {
                    eprintln!("killing {args:?}: {e}");
                }
                panic!("{args:?} never said {ready:?}: {said:?}");
            }
        }
    }
}

fn stop(mut child: std::process::Child, what: &str) {
    if let Err(e) = child.kill() {
        panic!("{what} died before it was stopped: {e}");
    }
    if let Err(e) = child.wait() {
        eprintln!("waiting for {what}: {e}");
    }
}

/// The demo, as written but for its ports: it serves a map that keyframes reach.
fn check_demo(args: Vec<String>, cwd: &Path) {
    let args = with_flag(args, "--http", "127.0.0.1:0");
    let args = with_flag(args, "--listen", "tcp/127.0.0.1:0");
    let (child, line) = start_server(&args, cwd, "live view http://");
    let addr = line
        .split("live view http://")
        .nth(1)
        .and_then(|rest| rest.split('/').next())
        .expect("an address")
        .to_owned();
    let runtime = tokio::runtime::Runtime::new().expect("runtime");
    let keyframes = runtime.block_on(common::within("the demo's map has keyframes", async {
        loop {
            let (status, _, body) = common::http_get(addr.as_str(), "/maps/demo", "").await;
            if status == 200 {
                let m: serde_json::Value = serde_json::from_slice(&body).expect("json");
                if let Some(n) = m["keyframes"].as_u64().filter(|&n| n > 0) {
                    return n;
                }
            }
            tokio::time::sleep(Duration::from_millis(250)).await;
        }
    }));
    assert!(keyframes > 0);
    stop(child, "demo");
}

/// `run`, as written but for its ports and state folder: it says it is running.
fn check_run(args: Vec<String>, cwd: &Path) {
    let args = with_flag(args, "--http", "127.0.0.1:0");
    let args = with_flag(args, "--listen", "tcp/127.0.0.1:0");
    let args = if args.iter().any(|a| a == "--state") {
        with_flag(args, "--state", "state")
    } else {
        args
    };
    let (child, line) = start_server(&args, cwd, "terrainmesh running");
    assert!(line.contains("/maps"), "{line}");
    stop(child, "run");
}

#[test]
fn every_readme_command_runs_as_written_or_names_its_test() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let readme = std::fs::read_to_string(root.join("README.md")).expect("README.md");
    let lines = readme_commands(&readme);
    assert!(lines.len() >= 10, "the README's commands: {lines:?}");
    let cwd = common::temp_dir("readme");
    let mut ran = Vec::new();
    let mut seen = std::collections::BTreeSet::new();
    for line in &lines {
        if let Some((_, file, test)) = COVERED.iter().find(|(p, _, _)| line.starts_with(p)) {
            if !file.is_empty() {
                let text = std::fs::read_to_string(root.join(file)).expect("the covering test");
                assert!(
                    text.contains(&format!("fn {test}(")),
                    "{line}: {file} has no test {test}"
                );
            }
            continue;
        }
        let args = terrainmesh_args(line)
            .unwrap_or_else(|| panic!("neither run here nor covered by a test: {line}"));
        // `cargo run --release -- demo` and `terrainmesh demo` are one command.
        if !seen.insert(args.clone()) {
            continue;
        }
        match args.first().map(String::as_str) {
            Some("demo") => check_demo(args, &cwd),
            Some("run") => check_run(args, &cwd),
            _ => {
                let mut cmd = std::process::Command::new(env!("CARGO_BIN_EXE_terrainmesh"));
                cmd.args(&args).current_dir(&cwd);
                let (ok, out) = common::run(cmd, LIMIT);
                assert!(ok, "`{line}` failed:\n{out}");
            }
        }
        ran.push(line.clone());
    }
    println!("ran {} README commands: {ran:#?}", ran.len());
    assert!(ran.iter().any(|l| l.contains(" demo")), "the first command");
    let _removed = std::fs::remove_dir_all(&cwd);
}

#[test]
fn readme_lines_are_parsed_as_a_shell_would() {
    let text = "x\n```sh\na --b 1   # c\n# only a comment\nd \\\n    --e f\n```\n```text\ng\n```\n";
    assert_eq!(readme_commands(text), vec!["a --b 1", "d --e f"]);
    assert_eq!(
        with_flag(
            vec!["run".into(), "--http".into(), "x".into()],
            "--http",
            "y"
        ),
        vec!["run", "--http", "y"]
    );
    assert_eq!(
        with_flag(vec!["run".into()], "--listen", "z"),
        vec!["run", "--listen", "z"]
    );
}
