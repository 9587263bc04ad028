//! `cobev import` through the real binary: the CoBEV Lightning checkpoint of
//! `tests/fixtures/import` becomes a checkpoint folder and a model config file, which
//! `cobev eval --checkpoint` and `cobev train --init-from` then use on a generated synthetic
//! set; and the command's errors (a broken checkpoint, a file that is none, a foreign output
//! folder) exit non-zero naming the file and the key, without panicking or writing anything.

use std::path::{Path, PathBuf};

use crate::common::*;

fn input(name: &str) -> PathBuf {
    cobev_testkit::fixtures::fixture_path(format!("import/{name}"))
}

/// A training config over the synthetic set in `root/data`, whose model is `model.json`.
fn train_config(root: &Path) -> PathBuf {
    let data = root.join("data");
    let split = data.join("single-infrastructure-split-data.json");
    let spec = |s: &str| serde_json::json!({"format": "dair", "root": data, "split": s, "split_file": split});
    let cfg = serde_json::json!({
        "model": "model.json",
        "data": {"train": spec("train"), "val": spec("val")},
        "train": {"epochs": 1, "batch_size": 2, "seed": 0, "lr": 0.0001,
                  "val_every_epochs": 0, "prefetch": 1},
        "eval": {"protocol": "dair-v2x-i"}
    });
    let p = root.join("train.json");
    std::fs::write(&p, serde_json::to_string_pretty(&cfg).unwrap()).unwrap();
    p
}

#[test]
fn import_then_eval_and_train_from_it() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    synth_small(&root.join("data"), &[]);
    let ck = root.join("imported");
    let model = root.join("model.json");
    let text = ok(&[
        "import",
        s(&input("cobev_visfuser.ckpt")),
        "--out",
        s(&ck),
        "--write-config",
        s(&model),
    ]);
    assert!(text.contains("a CoBEV Lightning checkpoint"), "{text}");
    assert!(text.contains("derived from the checkpoint"), "{text}");
    assert!(
        text.contains("VisFuser") && text.contains("Reference"),
        "{text}"
    );
    assert!(ck.join("model.safetensors").is_file() && ck.join("state.json").is_file());
    let m = json(&model);
    assert_eq!(m["convention"], "reference");
    assert_eq!(m["fusion"]["method"], "vis_fuser");
    assert_eq!(m["box_convention"], "reference_dx_w");

    let cfg = train_config(root);
    let ev = root.join("eval");
    let text = ok(&[
        "eval",
        "--checkpoint",
        s(&ck),
        "--config",
        s(&cfg),
        "--split",
        "val",
        "--out",
        s(&ev),
    ]);
    assert!(text.contains("AP|R40"), "{text}");
    let r = json(&ev.join("eval.json"));
    assert_eq!(r["num_frames"], 4);
    assert_eq!(std::fs::read_dir(ev.join("pred")).unwrap().count(), 4);

    let run = root.join("ft");
    let text = ok(&[
        "train",
        "--config",
        s(&cfg),
        "--out",
        s(&run),
        "--init-from",
        s(&ck),
        "--max-steps",
        "1",
        "--quiet",
    ]);
    assert!(text.contains("trained to step 1"), "{text}");

    // Importing again into the same folder replaces the previous import; a folder with other
    // files is refused unless --force.
    ok(&["import", s(&input("cobev_visfuser.ckpt")), "--out", s(&ck)]);
    std::fs::write(ck.join("notes.txt"), "mine").unwrap();
    let err = fails(&["import", s(&input("cobev_visfuser.ckpt")), "--out", s(&ck)]);
    assert!(
        err.contains("notes.txt") && err.contains("--force"),
        "{err}"
    );

    // --config with a training config: its model is the one imported into.
    let again = root.join("again");
    ok(&[
        "import",
        s(&input("cobev_visfuser.ckpt")),
        "--out",
        s(&again),
        "--config",
        s(&cfg),
    ]);
    assert_eq!(
        json(&again.join("state.json"))["model_config"],
        json(&ck.join("state.json"))["model_config"]
    );
}

#[test]
fn bad_inputs_fail_naming_the_file_and_the_key() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("ck");
    let err = fails(&["import", s(&input("broken.ckpt")), "--out", s(&out)]);
    assert!(err.contains("broken.ckpt"), "{err}");
    assert!(
        err.contains("model.backbone.depth_height_net.depth_se.conv_reduce.bias")
            && err.contains("model.head.task_heads.2.dim.1.weight"),
        "{err}"
    );
    assert!(!out.exists());
    let readme = dir.path().join("README.md");
    std::fs::write(&readme, "# not weights\n").unwrap();
    let err = fails(&["import", s(&readme), "--out", s(&out)]);
    assert!(
        err.contains("README.md") && err.contains("not a PyTorch checkpoint"),
        "{err}"
    );
    let err = fails(&["import", s(&input("resnet18.pth")), "--out", s(&out)]);
    assert!(err.contains("--config"), "{err}");
    assert!(!out.exists());
}
