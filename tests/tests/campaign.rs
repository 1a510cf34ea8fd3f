//! `rehearse --campaign FILE`: cases and faults as real process pairs, two at a time on their
//! own prefixes, gathered into one table with a verdict per case; bad files refused naming the
//! key.

use testkit::{command, expect_exit, read_json, run, TempDir};

#[test]
fn cases_run_as_process_pairs_and_get_a_verdict_each() {
    let dir = TempDir::new("rcampaign");
    let file = dir.join("cases.toml");
    // short runs (3 s of plant time): none settles, so only the explicit expectations count
    std::fs::write(
        &file,
        r#"
jobs = 2
[[case]]
name = "nominal"
duration = 3
expect_settled = false
[[case]]
name = "heavy-nan-state"
mass_scale = 1.5
inertia_scale = 1.5
duration = 3
fault = "nan-state"
fault_step = 5
[[case]]
name = "refused"
duration = 3
fault = "drop-state"
fault_step = 1000
expect_exit = 2
[[case]]
name = "expects-too-much"
duration = 3
"#,
    )
    .unwrap();
    let out_dir = dir.join("out");
    let mut c = command("rehearse");
    c.arg("--campaign").arg(&file).arg("--out").arg(&out_dir);
    let out = run("rehearse --campaign", c);
    // one case fails by design (a 3 s run cannot settle by 12 s): exit 1, the others pass
    expect_exit("rehearse --campaign", &out, 1, &[]);
    let table = String::from_utf8_lossy(&out.stdout);
    assert!(table.contains("3/4 cases passed"), "{table}");
    let s = read_json(&out_dir.join("campaign.json"));
    let cases = s["cases"].as_array().unwrap();
    let names: Vec<&str> = cases.iter().map(|c| c["name"].as_str().unwrap()).collect();
    assert_eq!(names, ["nominal", "heavy-nan-state", "refused", "expects-too-much"], "the file's order");
    let pass: Vec<bool> = cases.iter().map(|c| c["pass"].as_bool().unwrap()).collect();
    assert_eq!(pass, [true, true, true, false]);
    assert!(cases[3]["why"][0].as_str().unwrap().contains("not settled"), "{}", cases[3]);
    assert_eq!(cases[2]["exit"], 2);
    // real pairs: each ran its plant and controller in its own directory, on its own prefix
    let mut prefixes = Vec::new();
    for name in ["nominal", "heavy-nan-state", "expects-too-much"] {
        let summary = read_json(&out_dir.join(name).join("summary.json"));
        assert_eq!(summary["exit_codes"]["plant"], 0, "{name}");
        assert_eq!(summary["exit_codes"]["controller"], 0, "{name}");
        assert_eq!(summary["torques_above_umax"], 0, "{name}");
        prefixes.push(summary["prefix"].as_str().unwrap().to_string());
    }
    prefixes.sort();
    prefixes.dedup();
    assert_eq!(prefixes.len(), 3, "unique prefixes");
    let nan = read_json(&out_dir.join("heavy-nan-state/summary.json"));
    assert_eq!(nan["mass_scale"], 1.5);
    assert!(nan["rejected_samples"].as_object().unwrap().values().filter_map(|v| v.as_u64()).sum::<u64>() >= 1, "{}", nan["rejected_samples"]);
    assert!(std::fs::read_to_string(out_dir.join("campaign.txt")).unwrap().contains("FAIL: not settled"));
}

#[test]
fn bad_campaign_files_exit_2_naming_the_key() {
    let dir = TempDir::new("rcampaign-bad");
    let cases: [(&str, &str, &[&str]); 12] = [
        ("unknown", "[[case]]\nname = \"a\"\nmass = 1.0\n", &[]),
        // a value of the wrong type: the key and the case it is in
        ("type", "[[case]]\nname = \"a\"\n[[case]]\nname = \"b\"\nduration = \"x\"\n", &[]),
        ("jobs-type", "jobs = \"2\"\n[[case]]\nname = \"a\"\n", &[]),
        ("empty", "jobs = 1\n", &[]),
        ("dup", "[[case]]\nname = \"a\"\n[[case]]\nname = \"a\"\n", &[]),
        ("name", "[[case]]\nname = \"a/b\"\n", &[]),
        ("scale", "[[case]]\nname = \"a\"\nmass_scale = -1.0\n", &[]),
        ("fault", "[[case]]\nname = \"a\"\nfault = \"meteor\"\n", &[]),
        ("jobs", "jobs = 9\n[[case]]\nname = \"a\"\n", &[]),
        ("extra", "[[case]]\nname = \"a\"\n", &["--mass-scale", "2"]),
        // the ranges each case's rehearse checks: refused here, before any case starts
        ("small", "[[case]]\nname = \"a\"\ninertia_scale = 0.0005\n", &[]),
        ("slow", "[[case]]\nname = \"a\"\nmode = \"realtime\"\ntime_scale = 0.0005\n", &[]),
    ];
    let words = ["case[0].mass: unknown field", "case[1].duration: invalid type", "jobs: invalid type", "no [[case]]", "used twice", "case[0].name", "case[0].mass_scale", "case[0].fault", "jobs", "--mass-scale", "case[0].inertia_scale", "case[0].time_scale"];
    for ((tag, text, extra), word) in cases.iter().zip(words) {
        let file = dir.join(format!("{tag}.toml"));
        std::fs::write(&file, text).unwrap();
        let mut c = command("rehearse");
        c.arg("--campaign").arg(&file).arg("--out").arg(dir.join(tag)).args(*extra);
        expect_exit(&format!("rehearse --campaign {tag}"), &run(tag, c), 2, &[word]);
        assert!(!dir.join(tag).join("campaign.json").exists(), "{tag}: nothing run");
    }
    let file = dir.join("ok.toml");
    std::fs::write(&file, "[[case]]\nname = \"a\"\n").unwrap();
    let mut c = command("rehearse");
    c.arg("--campaign").arg(&file).args(["--campaign-jobs", "0"]).arg("--out").arg(dir.join("j0"));
    expect_exit("--campaign-jobs 0", &run("j0", c), 2, &["--campaign-jobs"]);
}

/// A campaign holds its `--out` while it runs: a second campaign (rehearse's or the
/// controller's) into it is refused (exit 2, naming the live one), not run into the same case
/// folders with one `campaign.json` contradicting the other's table.
#[test]
fn a_second_campaign_into_a_live_campaigns_folder_is_refused() {
    let dir = TempDir::new("rcampaign-two");
    let file = dir.join("cases.toml");
    std::fs::write(&file, "[[case]]\nname = \"long\"\nduration = 60\n").unwrap();
    let out_dir = dir.join("out");
    let mut c = command("rehearse");
    c.arg("--campaign").arg(&file).arg("--out").arg(&out_dir);
    let first = testkit::Proc::spawn("the first campaign", c);
    // its case is under way: the campaign holds the folder by then
    testkit::wait_for_file(&out_dir.join("long").join("rehearse.log"), std::time::Duration::from_secs(60));
    let mut second = command("rehearse");
    second.arg("--campaign").arg(&file).arg("--out").arg(&out_dir);
    let mut controllers = command("controller");
    controllers.args(["campaign", "--runs", "2", "--duration", "1", "--quiet", "--out"]).arg(&out_dir);
    for (what, c) in [("rehearse --campaign", second), ("controller campaign", controllers)] {
        let o = run(what, c);
        expect_exit(&format!("{what} into a live campaign's --out"), &o, 2, &["--out", "in use by a live campaign"]);
    }
    assert!(!out_dir.join("campaign.csv").exists(), "controller campaign wrote its table into the live campaign's folder");
    first.signal(libc::SIGINT);
    let o = first.finish();
    assert_eq!(o.status.code(), Some(130), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(read_json(&out_dir.join("campaign.json"))["cases"].is_array());
}

/// `rehearse --campaign` and `controller campaign` both write `campaign.json`, with different
/// contents: neither replaces the other's (each replaces its own earlier table).
#[test]
fn one_kind_of_campaign_does_not_replace_the_others_table() {
    let dir = TempDir::new("rcampaign-kinds");
    let file = dir.join("cases.toml");
    std::fs::write(&file, "[[case]]\nname = \"a\"\nduration = 1\nexpect_settled = false\n").unwrap();
    let rehearse_campaign = |out: &std::path::Path| {
        let mut c = command("rehearse");
        c.arg("--campaign").arg(&file).arg("--out").arg(out);
        run("rehearse --campaign", c)
    };
    let controller_campaign = |out: &std::path::Path| {
        let mut c = command("controller");
        c.args(["campaign", "--runs", "2", "--duration", "1", "--quiet", "--out"]).arg(out);
        run("controller campaign", c)
    };
    let (r, k) = (dir.join("rehearse"), dir.join("controller"));
    testkit::expect_success("rehearse --campaign", &rehearse_campaign(&r));
    let o = controller_campaign(&k);
    assert!(matches!(o.status.code(), Some(0 | 1)), "controller campaign: {}", String::from_utf8_lossy(&o.stderr));
    let (r_before, k_before) = (std::fs::read(r.join("campaign.json")).unwrap(), std::fs::read(k.join("campaign.json")).unwrap());
    expect_exit("controller campaign into rehearse's", &controller_campaign(&r), 2, &["campaign.json", "is not an earlier controller campaign"]);
    expect_exit("rehearse --campaign into controller's", &rehearse_campaign(&k), 2, &["campaign.json", "is not an earlier rehearse --campaign table"]);
    assert_eq!(std::fs::read(r.join("campaign.json")).unwrap(), r_before);
    assert_eq!(std::fs::read(k.join("campaign.json")).unwrap(), k_before);
    assert!(!k.join("a").exists(), "rehearse ran a case in controller campaign's folder");
    // a case folder that is a link to a folder elsewhere (an earlier rehearsal): refused, the
    // rehearsal there kept
    let linked = dir.join("linked");
    std::fs::create_dir_all(&linked).unwrap();
    std::os::unix::fs::symlink(r.join("a"), linked.join("a")).unwrap();
    let kept = std::fs::read(r.join("a").join("summary.json")).unwrap();
    expect_exit("rehearse --campaign with a linked case folder", &rehearse_campaign(&linked), 2, &["--out", "a: is a symbolic link, not a folder"]);
    assert_eq!(std::fs::read(r.join("a").join("summary.json")).unwrap(), kept);
    // each replaces its own
    testkit::expect_success("rehearse --campaign again", &rehearse_campaign(&r));
}
