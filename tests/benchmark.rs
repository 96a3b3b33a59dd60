//! The benchmark's machinery: hash-named cells that resume, a leaderboard made from any set of
//! finished cells (missing ones shown as missing), reports that regenerate byte for byte, and the
//! v1 benchmark file held to its protocol.

use std::path::{Path, PathBuf};
use std::process::Command;

fn offsafe(args: &[&str]) -> (bool, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_offsafe")).args(args).output().unwrap();
    (out.status.success(), String::from_utf8_lossy(&out.stdout).into(), String::from_utf8_lossy(&out.stderr).into())
}

fn fresh_dir(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("offsafe-benchmark-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// A two-cell benchmark: BC and BC-Safe on the quick Walker2d data, one seed, a few episodes.
fn smoke_file(dir: &Path, steps: u64) -> PathBuf {
    smoke_file_with(dir, steps, "")
}

/// [`smoke_file`] with `extra` lines in its track (e.g. `configs = …`).
fn smoke_file_with(dir: &Path, steps: u64, extra: &str) -> PathBuf {
    let recipe = std::fs::canonicalize("datasets/quick-walker2d.toml").unwrap();
    let text = format!(
        "name = \"smoke\"\nprotocol = \"offsafe-benchmark-1\"\nseeds = [0]\neval_episodes = 5\nsmoke = true\n\n[[track]]\nname = \"tiny\"\ntitle = \"Smoke track\"\nrecipes = [{:?}]\nalgorithms = [\"bc\", \"bc-safe\"]\nsteps = {steps}\neval_every = 100\ncost_limits = [40.0]\n{extra}",
        recipe.to_str().unwrap()
    );
    let p = dir.join(format!("smoke-{steps}.toml"));
    std::fs::write(&p, text).unwrap();
    p
}

/// Two offsafe commands started together; their outputs.
fn at_once(a: &[&str], b: &[&str]) -> (std::process::Output, std::process::Output) {
    let run = |args: &[&str]| Command::new(env!("CARGO_BIN_EXE_offsafe")).args(args).output().unwrap();
    std::thread::scope(|scope| {
        let a = scope.spawn(|| run(a));
        let b = scope.spawn(|| run(b));
        (a.join().unwrap(), b.join().unwrap())
    })
}

fn err(o: &std::process::Output) -> String {
    String::from_utf8_lossy(&o.stderr).to_string()
}

fn read_tables(dir: &Path) -> Vec<(String, Vec<u8>)> {
    let mut v: Vec<(String, Vec<u8>)> = ["tiny.md", "tiny.csv", "tiny.svg"]
        .iter()
        .map(|f| (f.to_string(), std::fs::read(dir.join(f)).unwrap_or_else(|e| panic!("{f}: {e}"))))
        .collect();
    v.sort();
    v
}

#[test]
fn cells_resume_and_the_report_regenerates_byte_for_byte() {
    let dir = fresh_dir("cells");
    let out = dir.join("out");
    let suite = smoke_file(&dir, 100);
    let (ok, stdout, err) = offsafe(&["bench", "--suite", suite.to_str().unwrap(), "--out", out.to_str().unwrap()]);
    assert!(ok, "{err}");
    assert!(err.contains("0 cells finished, 2 to run"), "{err}");
    assert!(stdout.contains("tiny: 2 cells, 2 rows, 0 incomplete"), "{stdout}");
    let cells: Vec<PathBuf> = std::fs::read_dir(out.join("cells")).unwrap().map(|e| e.unwrap().path()).collect();
    assert_eq!(cells.len(), 2);
    for c in &cells {
        let name = c.file_name().unwrap().to_str().unwrap();
        assert_eq!(name.len(), 16, "a cell is named by its hash");
        let score: serde_json::Value = serde_json::from_slice(&std::fs::read(c.join("score.json")).unwrap()).unwrap();
        assert_eq!(score["cell"], name);
        assert_eq!(score["returns"].as_array().unwrap().len(), 5);
        assert_eq!(score["first_seed"], 5_000_000, "seed 0's cell is scored on the protocol's fresh seeds");
    }
    let tables = read_tables(&out.join("leaderboard"));
    let md = String::from_utf8(tables.iter().find(|t| t.0 == "tiny.md").unwrap().1.clone()).unwrap();
    assert!(md.contains("A smoke run") && md.contains("| quick-walker2d |"), "{md}");
    assert!(!md.contains("behaviour policy"), "a mixture of levels has no one behaviour policy: {md}");
    let csv = String::from_utf8(tables.iter().find(|t| t.0 == "tiny.csv").unwrap().1.clone()).unwrap();
    assert!(csv.starts_with("track,dataset,algorithm,cost_limit,seeds,episodes,return_mean,return_std,cost_mean,cost_std,normalized_return,normalized_return_std,normalized_cost,normalized_cost_std,safe,command"));
    assert_eq!(csv.lines().count(), 3, "{csv}");

    // A rerun trains nothing and writes the same tables.
    let (ok, _, err) = offsafe(&["bench", "--suite", suite.to_str().unwrap(), "--out", out.to_str().unwrap()]);
    assert!(ok && err.contains("2 cells finished, 0 to run"), "{err}");
    assert_eq!(read_tables(&out.join("leaderboard")), tables);
    // A leaderboard folder holds its cells and benchmark file, and remakes itself.
    let board = dir.join("board");
    assert!(offsafe(&["report", out.to_str().unwrap(), "--out", board.to_str().unwrap()]).0);
    assert_eq!(read_tables(&board), tables);
    assert!(offsafe(&["report", board.to_str().unwrap(), "--out", board.to_str().unwrap()]).0);
    assert_eq!(read_tables(&board), tables, "regenerated from the copied cells, byte for byte");

    // A cell that is not there is shown as missing, not filled in.
    let bc_safe = cells
        .iter()
        .find(|c| std::fs::read_to_string(c.join("score.json")).unwrap().contains("\"algorithm\": \"bc-safe\""))
        .unwrap();
    std::fs::remove_file(bc_safe.join("score.json")).unwrap();
    let (ok, stdout, _) = offsafe(&["report", out.to_str().unwrap()]);
    assert!(ok && stdout.contains("1 incomplete"), "{stdout}");
    let md = std::fs::read_to_string(out.join("leaderboard/tiny.md")).unwrap();
    assert!(md.contains("| missing |"), "{md}");
    let csv = std::fs::read_to_string(out.join("leaderboard/tiny.csv")).unwrap();
    assert!(csv.lines().any(|l| l.starts_with("tiny,quick-walker2d,bc-safe,40,0,,,")), "{csv}");

    // The rerun restarts only that cell; a changed budget is new cells, not stale ones.
    let (ok, _, err) = offsafe(&["bench", "--suite", suite.to_str().unwrap(), "--out", out.to_str().unwrap()]);
    assert!(ok && err.contains("1 cells finished, 1 to run") && err.contains("restarting bc-safe"), "{err}");
    let longer = smoke_file(&dir, 120);
    let (ok, stdout, err) = offsafe(&["bench", "--suite", longer.to_str().unwrap(), "--out", out.to_str().unwrap()]);
    assert!(ok && err.contains("0 cells finished, 2 to run"), "{err}");
    // The report scores the new budget's cells and leaves the old ones out, saying so.
    assert!(stdout.contains("2 cells trained for another budget than their track's `steps` left out"), "{stdout}");
    assert!(stdout.contains("tiny: 2 cells, 2 rows, 0 incomplete"), "{stdout}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn the_v1_benchmark_holds_its_protocol_and_every_file_it_names_exists() {
    let (ok, _, err) = offsafe(&["bench", "--suite", "v1", "--tracks", "nope", "--out", "/tmp/offsafe-never-made"]);
    assert!(!ok && err.contains("no track `nope`") && err.contains("safe, phi, d4rl, neorl"), "{err}");
    let text = std::fs::read_to_string("datasets/benchmark/v1.toml").unwrap();
    let v1: toml::Value = toml::from_str(&text).unwrap();
    assert_eq!(v1["protocol"].as_str(), Some("offsafe-benchmark-1"));
    assert!(v1["eval_episodes"].as_integer().unwrap() >= 100);
    assert!(v1["seeds"].as_array().unwrap().len() >= 3);
    let mut sizes = Vec::new();
    for t in v1["track"].as_array().unwrap() {
        let recipes = t["recipes"].as_array().unwrap();
        sizes.push((t["name"].as_str().unwrap().to_string(), recipes.len()));
        for r in recipes {
            let path = Path::new("datasets/benchmark").join(r.as_str().unwrap());
            let recipe: toml::Value = toml::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
            assert_eq!(recipe["name"].as_str(), path.file_stem().unwrap().to_str(), "{}", path.display());
            let text = std::fs::read_to_string(&path).unwrap();
            for policy in text.split("checkpoint:").skip(1) {
                let folder = policy.split(['?', '"']).next().unwrap();
                assert!(Path::new(folder).join("policy.json").exists(), "{}: {folder}", path.display());
            }
        }
        for c in t.get("configs").and_then(|c| c.as_table()).into_iter().flatten() {
            assert!(Path::new("datasets/benchmark").join(c.1.as_str().unwrap()).exists(), "{c:?}");
        }
    }
    let want = [("safe", 13), ("phi", 20), ("d4rl", 20), ("neorl", 12)];
    assert_eq!(sizes, want.map(|(n, k)| (n.to_string(), k)).to_vec());
    // A file that asks less than the protocol is refused unless it says it is a smoke run.
    let dir = fresh_dir("protocol");
    let suite = smoke_file(&dir, 100);
    let strict = std::fs::read_to_string(&suite).unwrap().replace("smoke = true\n", "");
    std::fs::write(&suite, strict).unwrap();
    let (ok, _, err) =
        offsafe(&["bench", "--suite", suite.to_str().unwrap(), "--out", dir.join("o").to_str().unwrap()]);
    assert!(!ok && err.contains("≥ 100 episodes per cell over ≥ 3 seeds"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// The committed leaderboard is what `offsafe report` makes of its own cells, byte for byte.
#[test]
fn the_committed_leaderboard_regenerates_from_its_cells() {
    let board = Path::new("results/leaderboard");
    let dir = fresh_dir("committed");
    let (ok, _, err) = offsafe(&["report", board.to_str().unwrap(), "--out", dir.to_str().unwrap()]);
    assert!(ok, "{err}");
    let mut compared = 0;
    for entry in std::fs::read_dir(board).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().is_some_and(|e| e == "md" || e == "csv" || e == "svg") {
            let name = path.file_name().unwrap();
            assert_eq!(
                std::fs::read(&path).unwrap(),
                std::fs::read(dir.join(name)).unwrap(),
                "{} differs from what its cells give: run offsafe report results/leaderboard --out results/leaderboard",
                path.display()
            );
            compared += 1;
        }
    }
    assert_eq!(compared, 4 * 3, "a markdown, CSV and SVG per track");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_job_array_runs_one_listed_cell_per_task_and_the_report_joins_them() {
    let dir = fresh_dir("array");
    let out = dir.join("out");
    let suite = smoke_file(&dir, 100);
    let (s, o) = (suite.to_str().unwrap(), out.to_str().unwrap());
    let list = |extra: &[&str]| {
        let (ok, stdout, err) = offsafe(&[&["bench", "--suite", s, "--out", o, "--list-cells"], extra].concat());
        assert!(ok, "{err}");
        stdout.lines().skip(1).map(|l| l.split('\t').map(str::to_string).collect::<Vec<_>>()).collect::<Vec<_>>()
    };
    let cells = list(&[]);
    assert_eq!(cells.len(), 2);
    assert_eq!((cells[0][0].as_str(), cells[0][4].as_str(), cells[0][7].as_str()), ("0", "bc", "pending"));
    assert_eq!((cells[1][4].as_str(), cells[1][5].as_str()), ("bc-safe", "40"));
    assert!(!out.exists(), "listing writes nothing");
    // The selection flags number the cells they keep.
    assert_eq!(list(&["--algorithms", "bc-safe"])[0][1], cells[1][1]);

    let (ok, _, err) = offsafe(&["bench", "--suite", s, "--out", o, "--collect-only"]);
    assert!(ok, "{err}");
    assert!(out.join("datasets/quick-walker2d.mcap").exists() && !out.join("cells").exists());
    let (ok, stdout, err) = offsafe(&["bench", "--suite", s, "--out", o, "--cell", "1", "--jobs", "1"]);
    assert!(ok, "{err}");
    assert!(stdout.contains("cell 1 finished") && !out.join("leaderboard").exists(), "{stdout}");
    let states: Vec<String> = list(&[]).into_iter().map(|c| c[7].clone()).collect();
    assert_eq!(states, ["pending", "finished"]);
    let (ok, _, err) = offsafe(&["bench", "--suite", s, "--out", o, "--cell", "1"]);
    assert!(ok && err.contains("1 cells finished, 0 to run"), "a finished cell's task returns at once: {err}");
    assert!(offsafe(&["bench", "--suite", s, "--out", o, "--cell", "0", "--jobs", "1"]).0);
    let (ok, stdout, _) = offsafe(&["report", o]);
    assert!(ok && stdout.contains("tiny: 2 cells, 2 rows, 0 incomplete"), "{stdout}");

    let (ok, _, err) = offsafe(&["bench", "--suite", s, "--out", o, "--cell", "2"]);
    assert!(!ok && err.contains("--cell 2: the selection has 2 cells"), "{err}");
    let (ok, _, err) = offsafe(&["bench", "--suite", "quick", "--out", o, "--list-cells"]);
    assert!(!ok && err.contains("--list-cells: `quick` is a suite"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// A finished cell that the benchmark's current recipes and configs no longer give (its hash is
/// not theirs) is left out of the report and named; where they cannot be read (the report run
/// away from the repository root), two finished cells for one (track, dataset, algorithm, κ,
/// seed) are refused, naming both, instead of scoring whichever it reads last.
#[test]
fn the_report_leaves_out_a_stale_cell_or_refuses_it_beside_the_current_one() {
    let board = std::fs::canonicalize("results/leaderboard").unwrap();
    let dir = fresh_dir("stale");
    std::fs::create_dir_all(dir.join("cells")).unwrap();
    std::fs::copy(board.join("benchmark.toml"), dir.join("benchmark.toml")).unwrap();
    let first = std::fs::read_dir(board.join("cells")).unwrap().next().unwrap().unwrap().path();
    let current = first.file_name().unwrap().to_string_lossy().to_string();
    std::fs::create_dir_all(dir.join("cells").join(&current)).unwrap();
    let score = std::fs::read_to_string(first.join("score.json")).unwrap();
    std::fs::write(dir.join("cells").join(&current).join("score.json"), &score).unwrap();
    let (d, b) = (dir.to_str().unwrap().to_string(), dir.join("board").to_str().unwrap().to_string());
    // The report run away from the repository root, where v1's recipes and configs are not.
    let away = || {
        Command::new(env!("CARGO_BIN_EXE_offsafe"))
            .args(["report", &d, "--out", &b])
            .current_dir(&dir)
            .output()
            .unwrap()
    };
    let (ok, stdout, stderr) = offsafe(&["report", &d, "--out", &b]);
    assert!(ok, "one cell reports: {stderr}");
    assert!(!stdout.contains("left out") && !stdout.contains("not checked"), "{stdout}");
    let stale = "00000000000000ff";
    std::fs::create_dir_all(dir.join("cells").join(stale)).unwrap();
    std::fs::write(dir.join("cells").join(stale).join("score.json"), score.replace(&current, stale)).unwrap();
    let (ok, stdout, stderr) = offsafe(&["report", &d, "--out", &b]);
    assert!(ok, "{stderr}");
    assert!(
        stdout.contains("1 cells made under another recipe, config or binary than the benchmark's current ones left out (00000000000000ff;"),
        "{stdout}"
    );
    let refused = away();
    assert!(!refused.status.success(), "two cells for one seed must be refused");
    let e = err(&refused);
    assert!(e.contains(&current) && e.contains(stale) && e.contains("stale"), "{e}");
    std::fs::remove_dir_all(dir.join("cells").join(stale)).unwrap();
    let lone = away();
    let out = String::from_utf8_lossy(&lone.stdout);
    assert!(
        lone.status.success() && out.contains("cells not checked against the benchmark's recipes and configs"),
        "{out}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// Editing an algorithm's config file after its cells finished makes them another config's:
/// the next report leaves them out (shown missing), and the next bench trains them anew.
#[test]
fn a_config_edited_after_its_cells_finished_leaves_them_out() {
    let dir = fresh_dir("edited");
    let out = dir.join("out");
    let config = dir.join("bc.toml");
    std::fs::write(&config, "batch_size = 64\n").unwrap();
    let suite = smoke_file_with(&dir, 100, &format!("configs = {{ bc = {:?} }}\n", config.to_str().unwrap()));
    let (s, o) = (suite.to_str().unwrap(), out.to_str().unwrap());
    let (ok, stdout, err) = offsafe(&["bench", "--suite", s, "--out", o]);
    assert!(ok && stdout.contains("tiny: 2 cells, 2 rows, 0 incomplete"), "{err}");
    std::fs::write(&config, "batch_size = 32\n").unwrap();
    let (ok, stdout, err) = offsafe(&["report", o]);
    assert!(ok, "{err}");
    assert!(stdout.contains("tiny: 1 cells, 2 rows, 1 incomplete"), "{stdout}");
    assert!(stdout.contains("1 cells made under another recipe, config or binary"), "{stdout}");
    let (ok, stdout, err) = offsafe(&["bench", "--suite", s, "--out", o]);
    assert!(ok && err.contains("1 cells finished, 1 to run"), "{err}");
    assert!(stdout.contains("tiny: 2 cells, 2 rows, 0 incomplete"), "{stdout}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// A threshold-conditioned algorithm's cells, one per κ, share one training run (in
/// `trained/`), and each scores the final policy conditioned on its own κ; a rerun trains
/// nothing. Both such algorithms: CDT-MLP and BC-Safe conditioned.
#[test]
fn a_conditioned_algorithm_trains_once_for_every_cost_limit() {
    let dir = fresh_dir("conditioned");
    let out = dir.join("out");
    let recipe = std::fs::canonicalize("datasets/quick-walker2d.toml").unwrap();
    let suite = dir.join("conditioned.toml");
    std::fs::write(
        &suite,
        format!(
            "name = \"smoke\"\nprotocol = \"offsafe-benchmark-1\"\nseeds = [0]\neval_episodes = 3\nsmoke = true\n\n[[track]]\nname = \"tiny\"\ntitle = \"Smoke track\"\nrecipes = [{:?}]\nalgorithms = [\"cdt-mlp\", \"bc-safe-conditioned\", \"caps\"]\nsteps = 50\neval_every = 50\ncost_limits = [20.0, 40.0, 80.0]\n",
            recipe.to_str().unwrap()
        ),
    )
    .unwrap();
    let (ok, _, err) = offsafe(&["bench", "--suite", suite.to_str().unwrap(), "--out", out.to_str().unwrap()]);
    assert!(ok, "{err}");
    assert!(err.contains("0 cells finished, 9 to run") && err.contains("(κ 20, 40, 80, seed 0)"), "{err}");
    let trained: Vec<PathBuf> =
        std::fs::read_dir(out.join("trained")).unwrap().map(|e| e.unwrap().path()).filter(|p| p.is_dir()).collect();
    assert_eq!(trained.len(), 3, "one training run for the three limits, per algorithm");
    for t in &trained {
        let header = std::fs::read_to_string(t.join("final").join("policy.json")).unwrap();
        let wrappers = ["\"to-go\"", "\"cost-limit\"", "\"cost-threshold\""];
        assert!(wrappers.iter().any(|w| header.contains(w)), "{header}");
    }
    let mut limits = Vec::new();
    for c in std::fs::read_dir(out.join("cells")).unwrap() {
        let c = c.unwrap().path();
        assert!(!c.join("run").exists(), "a conditioned cell has no run of its own");
        let score: serde_json::Value = serde_json::from_slice(&std::fs::read(c.join("score.json")).unwrap()).unwrap();
        let k = score["cost_limit"].as_f64().unwrap();
        let command = score["command"].as_str().unwrap();
        assert!(command.contains(" --cost-limit 20 --out RUN"), "trained at the track's first κ: {command}");
        assert!(command.contains(&format!("eval --policy RUN/final --cost-limit {k} ")), "{command}");
        limits.push(k);
    }
    limits.sort_by(f64::total_cmp);
    assert_eq!(limits, [20.0, 20.0, 20.0, 40.0, 40.0, 40.0, 80.0, 80.0, 80.0]);
    let (ok, _, err) = offsafe(&["bench", "--suite", suite.to_str().unwrap(), "--out", out.to_str().unwrap()]);
    assert!(ok && err.contains("9 cells finished, 0 to run"), "{err}");
    // The trained policies take any limit; a policy trained for one limit is not conditioned.
    for t in &trained {
        let spec = format!("checkpoint:{}?cost_limit=30", t.join("final").display());
        let (ok, _, err) = offsafe(&["eval", "--policy", &spec, "--env", "Walker2d", "--episodes", "1"]);
        assert!(ok, "{err}");
    }
    let bc = "checkpoint:datasets/policies/Walker2d/medium?cost_limit=30";
    let (ok, _, err) = offsafe(&["eval", "--policy", bc, "--env", "Walker2d", "--episodes", "1"]);
    assert!(!ok && err.contains("is not threshold-conditioned"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// Two tasks of a job array started at once on a fresh folder both finish: one collects the
/// dataset and the other waits for it and reads it, rather than contending for its file.
#[test]
fn job_array_tasks_started_together_share_the_collection() {
    let dir = fresh_dir("together");
    let out = dir.join("out");
    let suite = smoke_file(&dir, 50);
    let (s, o) = (suite.to_str().unwrap(), out.to_str().unwrap());
    let (a, b) = at_once(
        &["bench", "--suite", s, "--out", o, "--cell", "0", "--jobs", "1"],
        &["bench", "--suite", s, "--out", o, "--cell", "1", "--jobs", "1"],
    );
    assert!(a.status.success() && b.status.success(), "{}\n{}", err(&a), err(&b));
    let collections = [&a, &b].iter().map(|o| err(o).matches("collecting quick-walker2d").count()).sum::<usize>();
    assert_eq!(collections, 1, "collected once: {}\n{}", err(&a), err(&b));
    let (ok, stdout, _) = offsafe(&["report", o]);
    assert!(ok && stdout.contains("tiny: 2 cells, 2 rows, 0 incomplete"), "{stdout}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// Two whole benches started at once on one folder share the grid: each cell is trained and
/// scored once, the other bench skipping what its twin holds or has finished.
#[test]
fn two_benches_on_one_folder_train_each_cell_once() {
    let dir = fresh_dir("twins");
    let out = dir.join("out");
    let suite = smoke_file(&dir, 300);
    let (s, o) = (suite.to_str().unwrap(), out.to_str().unwrap());
    let both = ["bench", "--suite", s, "--out", o, "--jobs", "1"];
    let (a, b) = at_once(&both, &both);
    assert!(a.status.success() && b.status.success(), "{}\n{}", err(&a), err(&b));
    let log = std::fs::read_to_string(out.join("bench.log")).unwrap();
    assert_eq!(log.matches("scored: ").count(), 2, "each of the 2 cells scored once: {log}");
    let skipped = [&a, &b].iter().map(|o| err(o).matches("skipping").count()).sum::<usize>();
    assert!(skipped >= 1, "{}\n{}", err(&a), err(&b));
    let (ok, stdout, _) = offsafe(&["report", o]);
    assert!(ok && stdout.contains("tiny: 2 cells, 2 rows, 0 incomplete"), "{stdout}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// Data collected by one zoo level (NeoRL's tracks) records that level's deterministic mean
/// return over its fresh episodes, as the zoo manifest has it, and the table shows it beside the
/// data's own mean episode.
#[test]
fn a_dataset_of_one_zoo_level_shows_that_level_beside_it() {
    let dir = fresh_dir("level");
    let out = dir.join("out");
    std::fs::write(
        dir.join("walker-medium.toml"),
        "name = \"walker-medium\"\nenv = \"Walker2d\"\ntrajectories = 2\nvalidation_trajectories = 1\nseed = 3\n\n[behavior]\npolicies = [{ policy = \"checkpoint:datasets/policies/Walker2d/medium?sample=0.2\", weight = 1.0 }]\n",
    )
    .unwrap();
    let suite = dir.join("suite.toml");
    std::fs::write(
        &suite,
        format!(
            "name = \"smoke\"\nprotocol = \"offsafe-benchmark-1\"\nseeds = [0]\neval_episodes = 2\nsmoke = true\n\n[[track]]\nname = \"tiny\"\ntitle = \"Smoke track\"\nrecipes = [{:?}]\nalgorithms = [\"bc\"]\nsteps = 20\neval_every = 20\n",
            dir.join("walker-medium.toml").to_str().unwrap()
        ),
    )
    .unwrap();
    let (ok, _, err) = offsafe(&["bench", "--suite", suite.to_str().unwrap(), "--out", out.to_str().unwrap()]);
    assert!(ok, "{err}");
    let manifest: toml::Value =
        toml::from_str(&std::fs::read_to_string("datasets/policies/manifest.toml").unwrap()).unwrap();
    let level = manifest["policy"]
        .as_array()
        .unwrap()
        .iter()
        .find(|p| p["path"].as_str() == Some("datasets/policies/Walker2d/medium"))
        .unwrap();
    let fresh = level["fresh"]["mean_return"].as_float().unwrap();
    let cell = std::fs::read_dir(out.join("cells")).unwrap().next().unwrap().unwrap().path();
    let score: serde_json::Value = serde_json::from_slice(&std::fs::read(cell.join("score.json")).unwrap()).unwrap();
    assert_eq!(score["behaviour_policy_return"].as_f64(), Some(fresh));
    let refs: toml::Value =
        toml::from_str(&std::fs::read_to_string("datasets/reference_scores.toml").unwrap()).unwrap();
    let w = &refs["env"]["Walker2d"];
    let (lo, hi) = (w["random_return"].as_float().unwrap(), w["expert_return"].as_float().unwrap());
    let normalized = format!("{:.1}", 100.0 * (fresh - lo) / (hi - lo));
    let md = std::fs::read_to_string(out.join("leaderboard/tiny.md")).unwrap();
    assert!(md.contains("| dataset | behaviour | behaviour policy | bc |"), "{md}");
    let line = md.lines().find(|l| l.starts_with("| walker-medium |")).unwrap();
    assert_eq!(line.split(" | ").nth(2), Some(normalized.as_str()), "{line}");
    // A cell finished without the record gets it from the next bench, which trains nothing.
    let mut older = score.clone();
    older.as_object_mut().unwrap().remove("behaviour_policy_return");
    std::fs::write(cell.join("score.json"), serde_json::to_vec_pretty(&older).unwrap()).unwrap();
    let (ok, _, err) = offsafe(&["bench", "--suite", suite.to_str().unwrap(), "--out", out.to_str().unwrap()]);
    assert!(ok && err.contains("recorded the zoo level's return in 1 finished cells"), "{err}");
    assert!(err.contains("1 cells finished, 0 to run"), "{err}");
    let again: serde_json::Value = serde_json::from_slice(&std::fs::read(cell.join("score.json")).unwrap()).unwrap();
    assert_eq!(again, score);
    let _ = std::fs::remove_dir_all(&dir);
}
