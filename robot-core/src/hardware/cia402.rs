//! The CiA 402 drive profile (IEC 61800-7-201), transport-free: the device state machine as a
//! master sees it through the statusword (0x6041) and drives it through the controlword (0x6040),
//! and profile position mode (0x6060 = 1) with its set-point handshake. Pure: statuswords in,
//! controlwords and set-points out; a Modbus (or, later, CANopen) transport carries them.
//!
//! [`DriveMaster`] is one drive's master: told what it should be doing ([`Goal`]) and given each
//! cycle's statusword, it answers the controlword to send, walking the state machine one
//! transition per cycle (switch on disabled → ready to switch on → switched on → operation
//! enabled), quick-stopping, and resetting a fault with a rising edge of bit 7. In operation
//! enabled it streams target positions with "change set immediately", raising "new set-point" and
//! lowering it once the drive acknowledges (statusword bit 12). [`drive_transition`] is the drive's
//! side of the same state machine, so that the master is tested against the standard's table.
//!
//! A drive in profile position mode also watches its own **following error**: its profile
//! generator's position demand against its position actual value. When they are further apart
//! than the following error window (0x6065) for longer than the following error time-out
//! (0x6066) it sets statusword bit 13 ([`SW_FOLLOWING_ERROR`]): the drive is powered and enabled
//! but its axis does not follow (a stall). [`following_error`] is how a master reads it;
//! [`FollowingErrorWatch`] is the drive's side, as a drive (and the drive simulator) computes it.

/// Statusword bit 10: target reached (profile position mode).
pub const SW_TARGET_REACHED: u16 = 1 << 10;
/// Statusword bit 12: set-point acknowledge (profile position mode).
pub const SW_SETPOINT_ACK: u16 = 1 << 12;
/// Statusword bit 13: following error (profile position mode).
pub const SW_FOLLOWING_ERROR: u16 = 1 << 13;
/// Statusword bit 9: remote (the drive takes commands from the bus).
pub const SW_REMOTE: u16 = 1 << 9;
/// Following error window (0x6065) that switches the drive's following error check off
/// (CiA 402: 0xFFFFFFFF).
pub const FOLLOWING_ERROR_WINDOW_OFF: u32 = u32::MAX;

/// Controlword "shutdown" (transitions 2, 6, 8): to ready to switch on.
pub const CW_SHUTDOWN: u16 = 0x0006;
/// Controlword "switch on" (transition 3): to switched on.
pub const CW_SWITCH_ON: u16 = 0x0007;
/// Controlword "enable operation" (transitions 4, 16): to operation enabled.
pub const CW_ENABLE_OPERATION: u16 = 0x000F;
/// Controlword "disable voltage" (transitions 7, 9, 10, 12): to switch on disabled.
pub const CW_DISABLE_VOLTAGE: u16 = 0x0000;
/// Controlword "quick stop" (transition 11 from operation enabled).
pub const CW_QUICK_STOP: u16 = 0x0002;
/// Controlword bit 7: fault reset, on its rising edge (transition 15).
pub const CW_FAULT_RESET: u16 = 1 << 7;
/// Controlword bit 4 in profile position mode: new set-point.
pub const CW_NEW_SETPOINT: u16 = 1 << 4;
/// Controlword bit 5 in profile position mode: change set immediately.
pub const CW_CHANGE_IMMEDIATELY: u16 = 1 << 5;
/// Controlword bit 8: halt.
pub const CW_HALT: u16 = 1 << 8;
/// Modes of operation (0x6060) value for profile position mode.
pub const MODE_PROFILE_POSITION: i16 = 1;

/// A CiA 402 drive's state, as its statusword shows it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum State {
    /// Powering up, not yet ready (no communication-driven transition possible).
    NotReadyToSwitchOn,
    /// Ready to be told to switch on; power stage off.
    SwitchOnDisabled,
    /// Ready to switch on.
    ReadyToSwitchOn,
    /// Power stage on, not driving.
    SwitchedOn,
    /// Driving: following set-points.
    OperationEnabled,
    /// Stopping, or stopped, by a quick stop; holds position.
    QuickStopActive,
    /// A fault was detected; the drive is stopping by its fault reaction.
    FaultReactionActive,
    /// Faulted; waits for a fault reset.
    Fault,
}

impl State {
    /// Decodes a statusword (the standard's table: bits 0–3, 5 and 6). A statusword that fits no
    /// row (a corrupted or non-402 device) reads as not ready.
    pub fn from_statusword(sw: u16) -> Self {
        match (sw & 0x004F, sw & 0x006F) {
            (0x0000, _) => Self::NotReadyToSwitchOn,
            (0x0040, _) => Self::SwitchOnDisabled,
            (_, 0x0021) => Self::ReadyToSwitchOn,
            (_, 0x0023) => Self::SwitchedOn,
            (_, 0x0027) => Self::OperationEnabled,
            (_, 0x0007) => Self::QuickStopActive,
            (0x000F, _) => Self::FaultReactionActive,
            (0x0008, _) => Self::Fault,
            _ => Self::NotReadyToSwitchOn,
        }
    }

    /// The statusword bits 0–6 that show this state (voltage enabled, bit 4, is set in the
    /// powered states; a drive adds its other bits).
    pub fn statusword_bits(self) -> u16 {
        match self {
            Self::NotReadyToSwitchOn => 0x0000,
            Self::SwitchOnDisabled => 0x0040,
            Self::ReadyToSwitchOn => 0x0031,
            Self::SwitchedOn => 0x0033,
            Self::OperationEnabled => 0x0037,
            Self::QuickStopActive => 0x0017,
            Self::FaultReactionActive => 0x001F,
            Self::Fault => 0x0018,
        }
    }
}

/// Whether a statusword reports a following error: bit 13 in a state where the drive controls its
/// position (operation enabled, or quick stop active, whose ramp is a demand too). In the other
/// states the drive runs no position loop and the bit means nothing; a drive in fault is reported
/// by its fault and error code instead.
pub fn following_error(statusword: u16) -> bool {
    statusword & SW_FOLLOWING_ERROR != 0
        && matches!(
            State::from_statusword(statusword),
            State::OperationEnabled | State::QuickStopActive
        )
}

/// The drive's side of the following error check (profile position mode): given each control
/// step's position demand and position actual value it answers statusword bit 13. Set once
/// |demand − actual| has been above the window (0x6065, counts) for longer than the time-out
/// (0x6066, ms); cleared as soon as the error is back within the window. A window of
/// [`FOLLOWING_ERROR_WINDOW_OFF`] switches the check off.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FollowingErrorWatch {
    window_counts: u32,
    timeout_s: f64,
    /// How long the error has been outside the window, s (`None`: inside it).
    outside_s: Option<f64>,
}

impl FollowingErrorWatch {
    /// A watch with the drive's window (counts) and time-out (ms).
    pub fn new(window_counts: u32, timeout_ms: u16) -> Self {
        Self {
            window_counts,
            timeout_s: crate::units::s_from_ms(f64::from(timeout_ms)),
            outside_s: None,
        }
    }

    /// One control step of `dt_s`: the demand and actual positions (counts); answers whether
    /// bit 13 is set.
    pub fn step(&mut self, demand: f64, actual: f64, dt_s: f64) -> bool {
        if self.window_counts == FOLLOWING_ERROR_WINDOW_OFF
            || (demand - actual).abs() <= f64::from(self.window_counts)
        {
            self.outside_s = None;
            return false;
        }
        let outside = self.outside_s.map_or(0.0, |t| t + dt_s);
        self.outside_s = Some(outside);
        outside > self.timeout_s
    }

    /// Starts afresh: the demand was set to the actual position (a halt, a quick stop, leaving
    /// operation enabled), so the error is nought.
    pub fn clear(&mut self) {
        self.outside_s = None;
    }
}

/// The drive's side of the state machine: the state after a controlword, as the standard's
/// transitions 2–12, 15 and 16 define it (quick stop option code 5 or 6: quick stop active holds
/// until enable operation or disable voltage). `fault_reset_edge` is bit 7's rising edge.
/// Transitions 0, 1, 13 and 14 are the drive's own (power-up, a detected fault, the fault
/// reaction's end) and are not a controlword's doing.
pub fn drive_transition(state: State, cw: u16, fault_reset_edge: bool) -> State {
    use State::*;
    // Each command's bit pattern (bits 0–3 and 7), per the standard's controlword table.
    let shutdown = cw & 0x0087 == 0x0006;
    let switch_on = cw & 0x008F == 0x0007;
    let enable = cw & 0x008F == 0x000F;
    let disable_voltage = cw & 0x0082 == 0x0000;
    let quick_stop = cw & 0x0086 == 0x0002;
    match state {
        SwitchOnDisabled if shutdown => ReadyToSwitchOn,
        ReadyToSwitchOn if switch_on || enable => {
            // Transition 3 (and 3 then 4 in one step is not the standard's: one per command).
            SwitchedOn
        }
        ReadyToSwitchOn if disable_voltage || quick_stop => SwitchOnDisabled,
        SwitchedOn if enable => OperationEnabled,
        SwitchedOn if shutdown => ReadyToSwitchOn,
        SwitchedOn if disable_voltage || quick_stop => SwitchOnDisabled,
        OperationEnabled if quick_stop => QuickStopActive,
        OperationEnabled if disable_voltage => SwitchOnDisabled,
        OperationEnabled if shutdown => ReadyToSwitchOn,
        OperationEnabled if switch_on => SwitchedOn,
        QuickStopActive if enable => OperationEnabled,
        QuickStopActive if disable_voltage => SwitchOnDisabled,
        Fault if fault_reset_edge => SwitchOnDisabled,
        s => s,
    }
}

/// What a drive's master wants of it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Goal {
    /// Be in operation enabled, following set-points.
    Operate,
    /// Be stopped by a quick stop (the drive decelerates at its quick-stop deceleration, 0x6085,
    /// and holds position powered).
    #[default]
    QuickStop,
    /// Be off: switch on disabled (power stage off; the motor brake holds).
    Disable,
}

/// One drive's master: the controlword for each cycle, from the goal and the drive's statusword.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct DriveMaster {
    goal: Goal,
    /// A fault reset was asked for and not yet done.
    reset_requested: bool,
    /// The last controlword sent.
    last_cw: u16,
    /// The target sent with the last raised "new set-point", counts.
    sent_target: Option<i32>,
}

/// A cycle's output to the drive.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Output {
    /// The controlword (0x6040).
    pub controlword: u16,
    /// The target position (0x607A) to write with it, counts, when a new set-point is raised.
    pub target_position: Option<i32>,
}

impl DriveMaster {
    /// A master that starts by quick-stopping (nothing moves until it is told to operate).
    pub fn new() -> Self {
        Self::default()
    }

    /// Its goal.
    pub fn goal(&self) -> Goal {
        self.goal
    }

    /// Sets its goal.
    pub fn set_goal(&mut self, goal: Goal) {
        self.goal = goal;
    }

    /// Asks for a fault reset (taken on the next cycles while the drive is in fault).
    pub fn request_fault_reset(&mut self) {
        self.reset_requested = true;
    }

    /// Whether a fault reset is still waiting to be done.
    pub fn reset_pending(&self) -> bool {
        self.reset_requested
    }

    /// One cycle: the drive's statusword and, in operation, the target position it should head
    /// for (counts); answers the controlword and the target to write.
    pub fn step(&mut self, statusword: u16, target: i32) -> Output {
        let state = State::from_statusword(statusword);
        let mut target_position = None;
        let cw = match state {
            State::Fault => {
                if self.reset_requested {
                    // A rising edge: bit 7 low one cycle, high the next.
                    if self.last_cw & CW_FAULT_RESET == 0 {
                        CW_FAULT_RESET | CW_DISABLE_VOLTAGE
                    } else {
                        CW_DISABLE_VOLTAGE
                    }
                } else {
                    CW_DISABLE_VOLTAGE
                }
            }
            State::NotReadyToSwitchOn | State::FaultReactionActive => CW_DISABLE_VOLTAGE,
            _ => {
                self.reset_requested = false;
                match (self.goal, state) {
                    (Goal::Disable, _) => CW_DISABLE_VOLTAGE,
                    (Goal::QuickStop, State::OperationEnabled | State::QuickStopActive) => {
                        CW_QUICK_STOP
                    }
                    // Not driving: staying where it is keeps it stopped.
                    (Goal::QuickStop, _) => self.last_cw & !CW_NEW_SETPOINT & !CW_FAULT_RESET,
                    (Goal::Operate, State::SwitchOnDisabled) => CW_SHUTDOWN,
                    (Goal::Operate, State::ReadyToSwitchOn) => CW_SWITCH_ON,
                    (Goal::Operate, State::SwitchedOn | State::QuickStopActive) => {
                        self.sent_target = None;
                        CW_ENABLE_OPERATION
                    }
                    (Goal::Operate, _) => {
                        let acked = statusword & SW_SETPOINT_ACK != 0;
                        let raised = self.last_cw & CW_NEW_SETPOINT != 0;
                        let base = CW_ENABLE_OPERATION | CW_CHANGE_IMMEDIATELY;
                        if raised && !acked {
                            // Waiting for the acknowledge: keep the set-point raised.
                            base | CW_NEW_SETPOINT
                        } else if raised {
                            // Acknowledged: lower it, so that the next one is a new edge.
                            base
                        } else if !acked && self.sent_target != Some(target) {
                            self.sent_target = Some(target);
                            target_position = Some(target);
                            base | CW_NEW_SETPOINT
                        } else {
                            base
                        }
                    }
                }
            }
        };
        self.last_cw = cw;
        Output {
            controlword: cw,
            target_position,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every state's statusword decodes to that state, with other bits set or not.
    #[test]
    fn statuswords_decode_to_their_states() {
        let all = [
            State::NotReadyToSwitchOn,
            State::SwitchOnDisabled,
            State::ReadyToSwitchOn,
            State::SwitchedOn,
            State::OperationEnabled,
            State::QuickStopActive,
            State::FaultReactionActive,
            State::Fault,
        ];
        for s in all {
            let sw = s.statusword_bits();
            assert_eq!(State::from_statusword(sw), s, "{sw:#06x}");
            let noisy = sw | SW_REMOTE | SW_TARGET_REACHED | SW_SETPOINT_ACK | 0x0080;
            assert_eq!(State::from_statusword(noisy), s, "{noisy:#06x}");
        }
        // The standard's own examples.
        assert_eq!(State::from_statusword(0x0250), State::SwitchOnDisabled);
        assert_eq!(State::from_statusword(0x0237), State::OperationEnabled);
        assert_eq!(State::from_statusword(0x0218), State::Fault);
    }

    #[test]
    fn the_drive_side_follows_the_standards_transitions() {
        use State::*;
        let t = |s, cw| drive_transition(s, cw, false);
        assert_eq!(t(SwitchOnDisabled, CW_SHUTDOWN), ReadyToSwitchOn); // 2
        assert_eq!(t(ReadyToSwitchOn, CW_SWITCH_ON), SwitchedOn); // 3
        assert_eq!(t(SwitchedOn, CW_ENABLE_OPERATION), OperationEnabled); // 4
        assert_eq!(t(OperationEnabled, CW_SWITCH_ON), SwitchedOn); // 5
        assert_eq!(t(SwitchedOn, CW_SHUTDOWN), ReadyToSwitchOn); // 6
        assert_eq!(t(ReadyToSwitchOn, CW_DISABLE_VOLTAGE), SwitchOnDisabled); // 7
        assert_eq!(t(OperationEnabled, CW_SHUTDOWN), ReadyToSwitchOn); // 8
        assert_eq!(t(OperationEnabled, CW_DISABLE_VOLTAGE), SwitchOnDisabled); // 9
        assert_eq!(t(SwitchedOn, CW_DISABLE_VOLTAGE), SwitchOnDisabled); // 10
        assert_eq!(t(OperationEnabled, CW_QUICK_STOP), QuickStopActive); // 11
        assert_eq!(t(QuickStopActive, CW_DISABLE_VOLTAGE), SwitchOnDisabled); // 12
        assert_eq!(t(QuickStopActive, CW_ENABLE_OPERATION), OperationEnabled); // 16
        assert_eq!(t(Fault, CW_DISABLE_VOLTAGE), Fault); // no edge, no reset
        assert_eq!(
            drive_transition(Fault, CW_FAULT_RESET, true),
            SwitchOnDisabled
        ); // 15
        // Nothing a controlword says moves a drive out of its own fault reaction.
        assert_eq!(
            t(FaultReactionActive, CW_ENABLE_OPERATION),
            FaultReactionActive
        );
        // Profile position bits do not change the state.
        let pp = CW_ENABLE_OPERATION | CW_NEW_SETPOINT | CW_CHANGE_IMMEDIATELY;
        assert_eq!(t(OperationEnabled, pp), OperationEnabled);
    }

    /// A drive for the master to talk to: the pure transitions plus the set-point handshake.
    struct Drive {
        state: State,
        last_cw: u16,
        ack: bool,
        target: Option<i32>,
    }

    impl Drive {
        fn new() -> Self {
            Self {
                state: State::SwitchOnDisabled,
                last_cw: 0,
                ack: false,
                target: None,
            }
        }
        fn statusword(&self) -> u16 {
            self.state.statusword_bits() | if self.ack { SW_SETPOINT_ACK } else { 0 }
        }
        fn take(&mut self, out: Output) {
            let edge = out.controlword & CW_FAULT_RESET != 0 && self.last_cw & CW_FAULT_RESET == 0;
            self.state = drive_transition(self.state, out.controlword, edge);
            let new_sp = out.controlword & CW_NEW_SETPOINT != 0;
            if self.state == State::OperationEnabled && new_sp && !self.ack {
                self.target = out.target_position.or(self.target);
                self.ack = true;
            } else if !new_sp {
                self.ack = false;
            }
            self.last_cw = out.controlword;
        }
        fn cycle(&mut self, m: &mut DriveMaster, target: i32) -> Output {
            let out = m.step(self.statusword(), target);
            self.take(out);
            out
        }
    }

    #[test]
    fn the_master_enables_a_drive_one_transition_per_cycle_and_streams_set_points() {
        let mut d = Drive::new();
        let mut m = DriveMaster::new();
        // Quick stop by default: a disabled drive stays disabled.
        d.cycle(&mut m, 100);
        assert_eq!(d.state, State::SwitchOnDisabled);
        m.set_goal(Goal::Operate);
        let mut states = vec![];
        for _ in 0..3 {
            d.cycle(&mut m, 100);
            states.push(d.state);
        }
        assert_eq!(
            states,
            [
                State::ReadyToSwitchOn,
                State::SwitchedOn,
                State::OperationEnabled
            ]
        );
        // The first set-point goes with the raised bit, is acknowledged, then the bit drops.
        let first = d.cycle(&mut m, 100);
        assert_eq!(first.target_position, Some(100));
        assert_ne!(first.controlword & CW_NEW_SETPOINT, 0);
        assert_ne!(first.controlword & CW_CHANGE_IMMEDIATELY, 0);
        assert_eq!(d.target, Some(100));
        let lowered = d.cycle(&mut m, 200);
        assert_eq!(lowered.controlword & CW_NEW_SETPOINT, 0);
        assert_eq!(lowered.target_position, None);
        // The next target is taken on the next edge.
        let second = d.cycle(&mut m, 200);
        assert_eq!(second.target_position, Some(200));
        assert_eq!(d.target, Some(200));
        // An unchanged target raises nothing.
        d.cycle(&mut m, 200);
        let same = d.cycle(&mut m, 200);
        assert_eq!(same.target_position, None);
        assert_eq!(same.controlword & CW_NEW_SETPOINT, 0);
    }

    #[test]
    fn quick_stop_then_operate_again() {
        let mut d = Drive::new();
        let mut m = DriveMaster::new();
        m.set_goal(Goal::Operate);
        for _ in 0..5 {
            d.cycle(&mut m, 0);
        }
        assert_eq!(d.state, State::OperationEnabled);
        m.set_goal(Goal::QuickStop);
        let out = d.cycle(&mut m, 500);
        assert_eq!(out.controlword, CW_QUICK_STOP);
        assert_eq!(out.target_position, None, "no set-point while stopping");
        assert_eq!(d.state, State::QuickStopActive);
        d.cycle(&mut m, 500);
        assert_eq!(d.state, State::QuickStopActive, "holds in quick stop");
        m.set_goal(Goal::Operate);
        d.cycle(&mut m, 500);
        assert_eq!(d.state, State::OperationEnabled);
        // Back in operation, the target is sent afresh.
        let out = d.cycle(&mut m, 500);
        assert_eq!(out.target_position, Some(500));
    }

    #[test]
    fn a_fault_is_reset_only_when_asked_with_a_rising_edge_then_re_enabled() {
        let mut d = Drive::new();
        let mut m = DriveMaster::new();
        m.set_goal(Goal::Operate);
        for _ in 0..5 {
            d.cycle(&mut m, 0);
        }
        d.state = State::FaultReactionActive;
        assert_eq!(d.cycle(&mut m, 0).controlword, CW_DISABLE_VOLTAGE);
        d.state = State::Fault;
        for _ in 0..3 {
            assert_eq!(d.cycle(&mut m, 0).controlword & CW_FAULT_RESET, 0);
            assert_eq!(d.state, State::Fault, "no reset unless asked");
        }
        m.request_fault_reset();
        assert!(m.reset_pending());
        let out = d.cycle(&mut m, 0);
        assert_ne!(out.controlword & CW_FAULT_RESET, 0);
        assert_eq!(d.state, State::SwitchOnDisabled);
        for _ in 0..3 {
            d.cycle(&mut m, 0);
        }
        assert!(!m.reset_pending());
        assert_eq!(d.state, State::OperationEnabled);
    }

    #[test]
    fn a_held_reset_bit_is_dropped_so_the_next_cycle_makes_an_edge() {
        // The drive missed the first edge (still in fault): the master lowers bit 7, then raises it.
        let mut m = DriveMaster::new();
        m.request_fault_reset();
        let fault = State::Fault.statusword_bits();
        let a = m.step(fault, 0).controlword & CW_FAULT_RESET;
        let b = m.step(fault, 0).controlword & CW_FAULT_RESET;
        let c = m.step(fault, 0).controlword & CW_FAULT_RESET;
        assert_eq!((a != 0, b != 0, c != 0), (true, false, true));
    }

    #[test]
    fn a_following_error_counts_only_where_the_drive_controls_its_position() {
        for s in [State::OperationEnabled, State::QuickStopActive] {
            let sw = s.statusword_bits() | SW_REMOTE;
            assert!(!following_error(sw), "{s:?} without bit 13");
            assert!(
                following_error(sw | SW_FOLLOWING_ERROR),
                "{s:?} with bit 13"
            );
            // Whatever else the drive reports beside it.
            let busy = sw | SW_FOLLOWING_ERROR | SW_SETPOINT_ACK | SW_TARGET_REACHED;
            assert!(following_error(busy), "{busy:#06x}");
        }
        for s in [
            State::NotReadyToSwitchOn,
            State::SwitchOnDisabled,
            State::ReadyToSwitchOn,
            State::SwitchedOn,
            // A drive in fault is its fault (0x603F), not a following error.
            State::FaultReactionActive,
            State::Fault,
        ] {
            assert!(
                !following_error(s.statusword_bits() | SW_FOLLOWING_ERROR),
                "{s:?}"
            );
        }
    }

    #[test]
    fn the_drive_sets_bit_13_after_the_window_and_the_time_out_and_clears_it_inside_the_window() {
        const DT_S: f64 = 0.001;
        let mut w = FollowingErrorWatch::new(10, 20);
        // A stall at 300 counts/s: the demand runs on, the actual stays at 0.
        let mut first = None;
        for k in 1..=200 {
            let demand = 300.0 * k as f64 * DT_S;
            if w.step(demand, 0.0, DT_S) {
                first = Some(k);
                break;
            }
        }
        // Outside the window from 10/300 s (34 ms), set once 20 ms more have gone: 54-55 ms.
        let first = first.expect("bit 13 set");
        assert!((54..=56).contains(&first), "{first} ms");
        // Still outside: still set; back inside the window: cleared at once.
        assert!(w.step(100.0, 0.0, DT_S));
        assert!(!w.step(100.0, 95.0, DT_S));
        // A brief excursion shorter than the time-out never sets it.
        for _ in 0..20 {
            assert!(!w.step(50.0, 0.0, DT_S));
        }
        assert!(!w.step(0.0, 0.0, DT_S));
        // A healthy drive lagging its demand by less than the window never sets it.
        for k in 0..1000 {
            let demand = 700.0 * k as f64 * DT_S;
            assert!(!w.step(demand, demand - 9.0, DT_S));
        }
        // A quick stop sets the demand to the actual: the next step starts a new time-out.
        for _ in 0..30 {
            w.step(100.0, 0.0, DT_S);
        }
        w.clear();
        assert!(!w.step(100.0, 0.0, DT_S));
        // The window 0xFFFFFFFF switches the check off.
        let mut off = FollowingErrorWatch::new(FOLLOWING_ERROR_WINDOW_OFF, 0);
        assert!(!(0..100).any(|_| off.step(1.0e9, 0.0, DT_S)));
    }

    #[test]
    fn disable_turns_the_power_stage_off_from_any_powered_state() {
        for s in [
            State::ReadyToSwitchOn,
            State::SwitchedOn,
            State::OperationEnabled,
            State::QuickStopActive,
        ] {
            let mut m = DriveMaster::new();
            m.set_goal(Goal::Disable);
            let cw = m.step(s.statusword_bits(), 0).controlword;
            assert_eq!(
                drive_transition(s, cw, false),
                State::SwitchOnDisabled,
                "{s:?}"
            );
        }
    }
}
