//! Octo's block-causal attention rules on the real octo-small-1.5 layout (690 tokens: 16
//! language + 2 × (256 primary + 64 wrist + 16 repeated language + 1 readout)); the tiny
//! layouts are compared entry by entry with the reference in octo_parity.

use std::path::Path;

use a4a_models::nn::octo::{attention_rules, groups};
use a4a_models::policies::octo::{DirConfig, Settings};
use anyhow::Result;

fn settings() -> Result<Settings> {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../fixtures/octo/octo_small_1_5_config.json");
    Ok(DirConfig::read(&path)?.settings(&path)?)
}

fn row_sum(rules: &[bool], l: usize, i: usize) -> usize {
    rules[i * l..(i + 1) * l].iter().filter(|&&b| b).count()
}

#[test]
fn the_690_token_layout_follows_the_group_rules() -> Result<()> {
    let s = settings()?;
    let gs = groups(&s.model, &[Some(256), Some(64)], 16);
    let names: Vec<&str> = gs.iter().map(|g| g.name.as_str()).collect();
    assert_eq!(names, ["task_language", "obs_primary", "obs_wrist", "obs_task_language", "readout_action"]);
    let rules = attention_rules(&gs, 2, true);
    let l = 690;
    assert_eq!(rules.len(), l * l);
    // Row sums measured on the reference mask (spec_octo.md 6.4).
    let (prefix, t0, t1) = (16, 16, 16 + 337);
    assert_eq!(row_sum(&rules, l, 0), 16, "prefix attends the prefix only");
    assert_eq!(row_sum(&rules, l, t0), 352, "obs at t0: prefix + obs of t0");
    assert_eq!(row_sum(&rules, l, t1), 688, "obs at t1: prefix + obs of t0 and t1");
    assert_eq!(row_sum(&rules, l, t0 + 336), 353, "readout t0");
    assert_eq!(row_sum(&rules, l, 689), 690, "readout t1 sees everything");
    let readouts = [t0 + 336, 689];
    for i in 0..l {
        for &j in &readouts {
            let q_is_readout = readouts.contains(&i);
            assert_eq!(rules[i * l + j], q_is_readout && j <= i, "token {i} → readout {j}");
        }
    }
    // The language prefix never attends observations; no token attends a later timestep.
    assert!((prefix..l).all(|j| !rules[j]));
    assert!((t0..t1).all(|i| (t1..l).all(|j| !rules[i * l + j])));
    Ok(())
}

#[test]
fn december_models_use_the_off_by_one_grouping() -> Result<()> {
    let s = settings()?;
    let gs = groups(&s.model, &[Some(256), Some(64)], 16);
    let new = attention_rules(&gs, 2, true);
    let old = attention_rules(&gs, 2, false);
    let l = 690;
    // Measured on the reference: 1008 entries differ; with side="left" the readout token counts
    // as an obs token, so the obs tokens of t0 attend the readout of t0.
    assert_eq!(new.iter().zip(&old).filter(|(a, b)| a != b).count(), 1008);
    let readout0 = 16 + 336;
    assert_eq!((16..16 + 336).filter(|&i| old[i * l + readout0]).count(), 336);
    assert_eq!((16..16 + 336).filter(|&i| new[i * l + readout0]).count(), 0);
    Ok(())
}

#[test]
fn a_missing_camera_drops_its_group() -> Result<()> {
    let s = settings()?;
    let gs = groups(&s.model, &[Some(256), None], 16);
    assert_eq!(gs.iter().map(|g| g.tokens).sum::<usize>(), 16 + 273);
    assert_eq!(attention_rules(&gs, 2, true).len(), 562 * 562);
    Ok(())
}
