//! Issue 12, outputs: no command deletes or overwrites what it did not create. Through the real
//! binary on a tiny synthetic set and a 1-step checkpoint: `export` refuses a folder holding the
//! user's files (unless --force) and replaces its own previous bundle; `eval --checkpoint`
//! refuses foreign folders, and a second run into the same --out leaves only its own
//! predictions; a failed eval leaves no partial predictions; `infer` refuses two inputs with
//! one file stem.

use std::path::{Path, PathBuf};

use crate::common::*;

struct Setup {
    _dir: tempfile::TempDir,
    root: PathBuf,
    data: PathBuf,
    config: PathBuf,
    ckpt: PathBuf,
}

fn setup() -> Setup {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().to_path_buf();
    let data = root.join("data");
    synth_small(&data, &[]);
    let split = data.join("single-infrastructure-split-data.json");
    let spec = |split_name: &str| {
        serde_json::json!({"format": "dair", "root": data, "split": split_name,
                           "split_file": split})
    };
    let mut model = json(&PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../configs/tiny.json"));
    model["decode"]["score_threshold"] = 0.0.into();
    model["decode"]["kitti_score_threshold"] = 0.0.into();
    let cfg = serde_json::json!({
        "model": model,
        "data": {"train": spec("train"), "val": spec("val")},
        "train": {"epochs": 1, "batch_size": 2, "seed": 0, "lr": 0.001,
                  "checkpoint_every_steps": 1, "val_every_epochs": 0, "prefetch": 1},
        "eval": {"protocol": "dair-v2x-i"}
    });
    let config = root.join("train.json");
    std::fs::write(&config, serde_json::to_string_pretty(&cfg).unwrap()).unwrap();
    let run = root.join("run");
    ok(&[
        "train",
        "--config",
        s(&config),
        "--out",
        s(&run),
        "--max-steps",
        "1",
        "--quiet",
    ]);
    Setup {
        _dir: dir,
        ckpt: checkpoint(&run, 1),
        root,
        data,
        config,
    }
}

fn files(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(dir)
        .map(|r| {
            r.map(|e| e.unwrap().file_name().to_string_lossy().to_string())
                .collect()
        })
        .unwrap_or_default();
    v.sort();
    v
}

#[test]
fn commands_never_destroy_or_mix_outputs() {
    let t = setup();
    let (c, ck) = (s(&t.config), s(&t.ckpt));

    // (Input policy, through the binary.) A head task naming a class the dataset does not
    // have is an error naming the field, before anything is written.
    let mut bad = json(&t.config);
    bad["model"]["head"]["tasks"][3][0] = "bicycel".into();
    let p = t.root.join("bad-classes.json");
    std::fs::write(&p, bad.to_string()).unwrap();
    let run = t.root.join("run-bad");
    let err = fails(&["train", "--config", s(&p), "--out", s(&run)]);
    assert!(
        err.contains("bad-classes.json")
            && err.contains("model.head.tasks[3][0]")
            && err.contains("bicycel"),
        "{err}"
    );
    assert!(!run.exists());

    // export: a folder with the user's files is refused and left alone.
    let out = t.root.join("mine");
    std::fs::create_dir_all(&out).unwrap();
    std::fs::write(out.join("thesis.tex"), "years of work").unwrap();
    let export = |dir: &Path, extra: &[&str]| {
        let mut a = vec!["export", "--checkpoint", ck, "--config", c, "--out", s(dir)];
        a.extend_from_slice(extra);
        a.into_iter().map(String::from).collect::<Vec<_>>()
    };
    let args = export(&out, &[]);
    let refs: Vec<&str> = args.iter().map(String::as_str).collect();
    let err = fails(&refs);
    assert!(
        err.contains("thesis.tex") && err.contains("--force"),
        "{err}"
    );
    assert_eq!(
        std::fs::read_to_string(out.join("thesis.tex")).unwrap(),
        "years of work"
    );
    // Its own previous output is replaced; an empty or missing folder is fine.
    let bundle = t.root.join("bundle");
    for _ in 0..2 {
        let args = export(&bundle, &[]);
        ok(&args.iter().map(String::as_str).collect::<Vec<_>>());
        assert!(bundle.join("bundle.json").is_file());
    }
    // --force replaces the user's folder (explicitly asked for).
    let args = export(&out, &["--force"]);
    ok(&args.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(out.join("bundle.json").is_file() && !out.join("thesis.tex").exists());

    // eval --checkpoint: a foreign folder is refused.
    let foreign = t.root.join("notes");
    std::fs::create_dir_all(&foreign).unwrap();
    std::fs::write(foreign.join("todo.md"), "x").unwrap();
    let eval = |dir: &Path, limit: &str| {
        vec![
            "eval".to_string(),
            "--checkpoint".into(),
            ck.into(),
            "--config".into(),
            c.into(),
            "--split".into(),
            "val".into(),
            "--limit".into(),
            limit.into(),
            "--out".into(),
            s(dir).into(),
        ]
    };
    let args = eval(&foreign, "4");
    let err = fails(&args.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(err.contains("todo.md"), "{err}");
    assert_eq!(files(&foreign), ["todo.md"]);
    // Two runs into one folder: the second (fewer frames) leaves only its own predictions.
    let ev = t.root.join("eval");
    let args = eval(&ev, "4");
    ok(&args.iter().map(String::as_str).collect::<Vec<_>>());
    assert_eq!(files(&ev.join("pred")).len(), 4);
    let args = eval(&ev, "2");
    ok(&args.iter().map(String::as_str).collect::<Vec<_>>());
    assert_eq!(files(&ev.join("pred")).len(), 2);
    assert_eq!(json(&ev.join("eval.json"))["num_frames"], 2);

    // A failed eval (the last val image is corrupt) leaves no partial predictions and no
    // stale report behind.
    let split = json(&t.data.join("single-infrastructure-split-data.json"));
    let last = split["val"]
        .as_array()
        .unwrap()
        .last()
        .unwrap()
        .as_str()
        .unwrap()
        .to_string();
    std::fs::write(t.data.join(format!("image/{last}.jpg")), b"not an image").unwrap();
    let args = eval(&ev, "4");
    let err = fails(&args.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(err.contains(&last), "{err}");
    assert!(
        files(&ev.join("pred")).is_empty(),
        "{:?}",
        files(&ev.join("pred"))
    );
    assert!(!ev.join("eval.json").exists());

    // infer: two inputs with one file stem would overwrite each other's outputs.
    let first = split["val"][0].as_str().unwrap();
    let img = t.data.join(format!("image/{first}.jpg"));
    let other = t.root.join("other");
    std::fs::create_dir_all(&other).unwrap();
    std::fs::copy(&img, other.join(format!("{first}.jpg"))).unwrap();
    let inf = t.root.join("infer");
    let err = fails(&[
        "infer",
        "--bundle",
        s(&bundle),
        s(&img),
        s(&other.join(format!("{first}.jpg"))),
        "--out",
        s(&inf),
    ]);
    assert!(err.contains("same file stem"), "{err}");
    assert!(files(&inf).is_empty());
    // …and a folder holding something else is refused.
    let err = fails(&[
        "infer",
        "--bundle",
        s(&bundle),
        s(&img),
        "--out",
        s(&foreign),
    ]);
    assert!(err.contains("todo.md"), "{err}");

    // perturb: refused before the sweep into a folder of other files; its own output is
    // replaced. (The corrupt val image above is the 4th: 2 frames stay clear of it.)
    let perturb = |out: &Path| {
        vec![
            "perturb".to_string(),
            "--checkpoint".into(),
            s(&t.ckpt).into(),
            "--config".into(),
            s(&t.config).into(),
            "--focal".into(),
            "--limit".into(),
            "2".into(),
            "--out".into(),
            s(out).into(),
            "--quiet".into(),
        ]
    };
    let args = perturb(&foreign);
    let err = fails(&args.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(err.contains("todo.md") && err.contains("--force"), "{err}");
    assert_eq!(files(&foreign), ["todo.md"]);
    let pd = t.root.join("perturb");
    for _ in 0..2 {
        let args = perturb(&pd);
        ok(&args.iter().map(String::as_str).collect::<Vec<_>>());
    }
    assert_eq!(files(&pd), ["robustness.json", "robustness.txt"]);
    // A noise-magnitude sweep's point: the σ given is the σ drawn and recorded…
    let mut args = perturb(&pd);
    args.extend(["--focal-std".into(), "0.4".into()]);
    ok(&args.iter().map(String::as_str).collect::<Vec<_>>());
    let r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(pd.join("robustness.json")).unwrap())
            .unwrap();
    assert_eq!(r["noise"]["focal_std"], 0.4, "{}", r["noise"]);
    assert_eq!(r["noise"]["roll_std_deg"], 1.67);
    // …and one out of range is refused before the sweep, naming the flag's field.
    let fresh = t.root.join("perturb-bad");
    let mut args = perturb(&fresh);
    args.extend(["--roll-std-deg".into(), "20".into()]);
    let err = fails(&args.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(
        err.contains("roll_std_deg") && err.contains("--roll-std-deg"),
        "{err}"
    );
    assert!(files(&fresh).is_empty());
}
