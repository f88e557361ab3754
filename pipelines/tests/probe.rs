//! The memory probe on real BalanceBar demos: the state tells the centre of mass once the
//! expert heads for it, bad columns are named, and the report renders.

use wksp_pipelines::config::{CollectConfig, SourceConfig, TaskConfig};
use wksp_pipelines::experiments::pipeline;
use wksp_pipelines::probe::{ProbeConfig, probe};

#[test]
fn the_state_tells_the_centre_of_mass_on_the_way_to_the_second_grasp() {
    let dir = tempfile::tempdir().unwrap();
    let task: TaskConfig = serde_json::from_value(serde_json::json!({
        "task": "balance-bar", "com_offsets": [-0.12, 0.12], "station": { "image_size": 16 }
    }))
    .unwrap();
    let demos = pipeline(2, SourceConfig::Collect(CollectConfig { task, episodes: 12, seed: 3 }), vec![], dir.path().join("demos")).unwrap();
    // Offset 1000 is past every episode's end: no accuracy there, and the report still
    // round-trips through JSON (a manipulation cell stores it).
    let config = ProbeConfig { features: vec!["observation.state".into()], from: 0, to: 1000, step: 60, folds: 4, ..ProbeConfig::default() };
    let report = probe(&demos, &config).unwrap();
    assert_eq!(report.classes.values().sum::<usize>(), 12, "{report:?}");
    assert_eq!(report.classes.len(), 2);
    assert_eq!(report.without_anchor, 0);
    let late = &report.points[1];
    assert_eq!((late.offset, late.episodes), (60, 12));
    // Sixty steps after the first lift the arm is on its way to the second grasp (the two
    // centres of mass are 24 cm apart); at the lift it is not.
    let late_accuracy = late.accuracy[0].unwrap();
    assert!(late_accuracy >= 0.9 && late_accuracy > late.chance + 0.2, "{}", report.to_markdown());
    let past = report.points.last().unwrap();
    assert_eq!((past.offset, past.episodes, past.accuracy.clone()), (960, 0, vec![None]));
    assert!(report.to_markdown().contains("| 960 | 0 | 0.00 | - |"), "{}", report.to_markdown());
    let json = serde_json::to_string(&report).unwrap();
    assert_eq!(serde_json::from_str::<wksp_pipelines::probe::ProbeReport>(&json).unwrap(), report);
    assert!(report.to_markdown().contains("| 60 | 12 |"), "{}", report.to_markdown());

    let changing = probe(&demos, &ProbeConfig { target: "privileged.tilt".into(), ..config.clone() }).unwrap_err().to_string();
    assert!(changing.contains("privileged.tilt") && changing.contains("constant within an episode") && changing.contains("episode 0"), "{changing}");
    let missing = probe(&demos, &ProbeConfig { features: vec!["workspace.token".into()], ..config.clone() }).unwrap_err().to_string();
    assert!(missing.contains("workspace.token") && missing.contains("no such column"), "{missing}");
    let bad = probe(&demos, &ProbeConfig { folds: 1, ..config }).unwrap_err().to_string();
    assert!(bad.contains("folds >= 2"), "{bad}");
}
