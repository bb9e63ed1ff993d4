//! The stored path: samples tagged with their transfer's record where they are made, decimated to
//! the stored rates in robot time, covering a transfer from its first tick to its last and
//! nothing else; a full queue leaves a reported gap, never a silent one.

use super::*;

/// Ticks of the loop per stored telemetry sample at the shipped rate.
fn every_ticks(rig: &Rig) -> u64 {
    (rig.planner.robot().control.rate_hz / TELEMETRY_STORE_HZ).round() as u64
}

/// Runs a whole transfer filed under `record` and lets the robot idle a while after it.
fn whole_transfer(rig: &mut Rig, record: u64) {
    assert!(rig.send(Command::FileUnder(record)).is_ok());
    rig.run_for(0.5);
    rig.start();
    rig.run_until(Phase::AwaitingSling, 60.0);
    assert_eq!(rig.send(Command::ConfirmSling), Ok(Phase::Lift));
    rig.run_until(Phase::Completed, 300.0);
    rig.run_for(0.5);
}

#[test]
fn a_transfer_is_stored_from_its_first_tick_to_its_last_at_the_stored_rates() {
    let mut rig = Rig::new();
    whole_transfer(&mut rig, 7);
    let every = every_ticks(&rig);
    let stored = &rig.stored;
    assert!(stored.len() > 100, "{} samples", stored.len());
    assert!(stored.iter().all(|s| s.record == Some(7)));
    assert!(stored.iter().all(|s| s.phase != Phase::Idle));
    assert_eq!(
        stored[0].phase,
        Phase::Approach,
        "the start's tick is first"
    );
    assert_eq!(
        stored.last().map(|s| s.phase),
        Some(Phase::Completed),
        "the completion's tick is last"
    );
    for w in stored.windows(2) {
        assert!(w[1].tick > w[0].tick);
        assert!(
            w[1].tick - w[0].tick <= every,
            "{} → {}",
            w[0].tick,
            w[1].tick
        );
    }
    // Every map of the transfer, on a 10 Hz grid: no gap beyond two storage periods.
    let maps = &rig.stored_maps;
    assert!(maps.iter().all(|m| m.record == Some(7)));
    let period_s = 1.0 / PRESSURE_STORE_HZ;
    for w in maps.windows(2) {
        let dt = w[1].t_s - w[0].t_s;
        assert!(
            dt > 0.5 * period_s && dt <= 2.0 * period_s,
            "maps {} s apart",
            dt
        );
    }
    assert!(maps[0].t_s - stored[0].t_s <= 2.0 * period_s);
    let end = stored.last().map_or(0.0, |s| s.t_s);
    assert!(end - maps.last().map_or(0.0, |m| m.t_s) <= 2.0 * period_s);
    let stats = rig.handle.counters.stats();
    assert_eq!(
        stats.stored_telemetry_dropped + stats.stored_pressure_dropped,
        0
    );
    assert!(
        !rig.events.iter().any(|e| matches!(e, Event::RecordGap(_))),
        "no gap"
    );
}

#[test]
fn the_next_transfer_is_filed_under_its_own_record() {
    let mut rig = Rig::new();
    whole_transfer(&mut rig, 1);
    let first = rig.stored.len();
    // Back to the start: the second transfer runs the same plan from the same place.
    rig.plan = rig
        .planner
        .plan(&rig.plan.request, &rig.runner.engine().measured_axes())
        .unwrap();
    rig.sim
        .set_scenario(crate::hardware::sim::Scenario::from_plan(
            &rig.planner,
            &rig.plan,
        ));
    whole_transfer(&mut rig, 2);
    assert!(rig.stored[..first].iter().all(|s| s.record == Some(1)));
    assert!(rig.stored[first..].iter().all(|s| s.record == Some(2)));
    assert!(rig.stored.len() > first + 100);
}

#[test]
fn a_transfer_without_a_record_stores_nothing() {
    let mut rig = Rig::new();
    rig.start_and_lift();
    rig.run_until(Phase::Completed, 300.0);
    assert!(rig.stored.is_empty());
    assert!(rig.stored_maps.is_empty());
}

#[test]
fn a_full_stored_queue_leaves_a_reported_gap() {
    // Queues holding 2 s of robot time, and nobody reading them for 5 s of the transfer.
    let mut rig = Rig::holding(RobotParams::shipped(), false, 2.0);
    assert_eq!(rig.send(Command::FileUnder(9)), Ok(Phase::Idle));
    rig.start();
    rig.drain_stored = false;
    rig.run_for(5.0);
    rig.drain_stored = true;
    rig.run_until(Phase::AwaitingSling, 60.0);
    assert_eq!(rig.send(Command::ConfirmSling), Ok(Phase::Lift));
    rig.run_until(Phase::Completed, 300.0);
    let gaps: Vec<RecordGap> = rig
        .events
        .iter()
        .filter_map(|e| match e {
            Event::RecordGap(g) => Some(*g),
            _ => None,
        })
        .collect();
    let stats = rig.handle.counters.stats();
    let telemetry: Vec<&RecordGap> = gaps
        .iter()
        .filter(|g| g.stream == StoredStream::Telemetry)
        .collect();
    assert_eq!(telemetry.len(), 1, "{gaps:?}");
    let g = telemetry[0];
    assert_eq!(g.record, 9);
    assert_eq!(g.dropped, stats.stored_telemetry_dropped);
    assert!(g.dropped > 50, "{g:?}");
    // The gap lies between the last sample before it and the first after.
    let before = rig.stored.iter().rfind(|s| s.tick < g.from_tick).unwrap();
    let after = rig.stored.iter().find(|s| s.tick > g.to_tick).unwrap();
    let every = every_ticks(&rig);
    assert_eq!(g.from_tick - before.tick, every);
    assert_eq!(after.tick - g.to_tick, every);
    assert_eq!((g.to_tick - g.from_tick) / every + 1, g.dropped);
    let pressure: u64 = gaps
        .iter()
        .filter(|g| g.stream == StoredStream::Pressure)
        .map(|g| g.dropped)
        .sum();
    assert_eq!(pressure, stats.stored_pressure_dropped);
    assert!(pressure > 0);
}

#[test]
fn survey_stages_are_summarised_from_every_frame_with_their_record() {
    let mut rig = Rig::new();
    whole_transfer(&mut rig, 4);
    let summaries: Vec<(Option<u64>, crate::tactile::SurveyStage, usize)> = rig
        .events
        .iter()
        .filter_map(|e| match e {
            Event::ComfortStage {
                record,
                stage,
                stats,
            } => Some((*record, *stage, stats.maps)),
            _ => None,
        })
        .collect();
    assert!(summaries.len() >= 3, "{summaries:?}");
    assert!(
        summaries
            .iter()
            .all(|(r, _, maps)| *r == Some(4) && *maps > 0)
    );
    let lowering = summaries
        .iter()
        .find(|(_, s, _)| *s == crate::tactile::SurveyStage::Lowering)
        .expect("the lowering is summarised");
    // Its statistics come from every map of the stage: all the engine saw of it by the end.
    let all = rig
        .runner
        .engine()
        .comfort_stats(crate::tactile::SurveyStage::Lowering)
        .expect("the lowering's statistics");
    assert_eq!(lowering.2, all.maps, "{lowering:?}");
}
