//! The loop's side of a bus: devices that implement robot-core's device traits over the newest
//! sample a bus thread left in its [`Exchange`](super::Exchange), and leave their set-points
//! there. Non-blocking and allocation-free: a `try_lock` over a few words, or the copy already
//! held. A sample older than the bus's stale budget is a [`DeviceError::Stale`]; a drive that has
//! not answered for longer than that budget, answered with an exception, is in fault, reports a
//! following error (a stall, its statusword bit 13) or is unreachable gives its error
//! ([`DriveSample::error`](super::DriveSample::error)), and the device's reading is then empty.

use super::{DriveSample, Shared};
use robot_core::hardware::file::BusDevice;
use robot_core::hardware::{
    AxisCommand, AxisReading, DeviceError, HardwareError, Lifecycle, LifecycleState,
    PositionedAxis, RodCommand, RodReading, SafetyIo, SafetyReading, SpreaderRods,
};
use robot_core::mechanism::LEGS;
use std::sync::Arc;
use std::sync::atomic::Ordering;

/// Most drives one device has (the rods' four).
const DRIVES_MAX: usize = LEGS;

/// One device's drives on one bus: which of the bus's drives, and the last copy of their samples.
pub struct DriveLink {
    shared: Arc<Shared>,
    first: usize,
    count: usize,
    samples: [DriveSample; DRIVES_MAX],
    taken_ns: u64,
    /// Set-points not yet handed over (the bus thread held the exchange).
    pending: [Option<i32>; DRIVES_MAX],
    state: LifecycleState,
}

impl DriveLink {
    /// Drives `first..first + count` of the bus.
    pub fn new(shared: Arc<Shared>, first: usize, count: usize) -> Self {
        Self {
            shared,
            first,
            count: count.min(DRIVES_MAX),
            samples: [DriveSample::default(); DRIVES_MAX],
            taken_ns: 0,
            pending: [None; DRIVES_MAX],
            state: LifecycleState::Unconfigured,
        }
    }

    /// Takes the newest samples if the exchange is free, then checks their age and each drive's
    /// link and state: the first failure, or the samples.
    fn sample(&mut self) -> Result<&[DriveSample], DeviceError> {
        if let Ok(e) = self.shared.exchange.try_lock() {
            self.samples[..self.count]
                .copy_from_slice(&e.samples[self.first..self.first + self.count]);
            self.taken_ns = e.taken_ns;
        }
        let spec = &self.shared.spec;
        let timeout_ms = spec.timeout_ms.round() as u32;
        if self.taken_ns == 0 {
            return Err(DeviceError::Disconnected { drive: 1 });
        }
        let now_ns = self.shared.now_ns();
        let age_ns = now_ns.saturating_sub(self.taken_ns);
        let budget_ns = (spec.stale_after_ms() * 1.0e6) as u64;
        if age_ns > budget_ns {
            return Err(DeviceError::Stale {
                drive: 1,
                age_ms: (age_ns / 1_000_000).min(u64::from(u32::MAX)) as u32,
            });
        }
        for (i, s) in self.samples[..self.count].iter().enumerate() {
            if let Some(e) = s.error(i as u8 + 1, now_ns, budget_ns, timeout_ms) {
                return Err(e);
            }
        }
        Ok(&self.samples[..self.count])
    }

    /// Leaves each drive's target position (counts) for the bus thread.
    fn put(&mut self, targets: impl Iterator<Item = i32>) {
        for (slot, t) in self.pending[..self.count].iter_mut().zip(targets) {
            *slot = Some(t);
        }
        if let Ok(mut e) = self.shared.exchange.try_lock() {
            let range = self.first..self.first + self.count;
            for (slot, pending) in e.targets[range].iter_mut().zip(&mut self.pending) {
                if let Some(t) = pending.take() {
                    *slot = Some(t);
                }
            }
        }
    }

    fn transition(
        &mut self,
        device: &'static str,
        action: &'static str,
        from: LifecycleState,
        to: LifecycleState,
    ) -> Result<(), HardwareError> {
        if self.state != from {
            return Err(HardwareError::InvalidTransition {
                device,
                action,
                state: self.state,
            });
        }
        self.state = to;
        Ok(())
    }

    /// A failed device stops every drive on its bus at once.
    fn on_error(&self) {
        self.shared.failed.store(true, Ordering::Relaxed);
    }

    /// The way back: let the drives move again (once the brakes are off) and ask each faulted
    /// drive for a fault reset; a dropped connection is reopened by the bus thread each cycle.
    fn reset(&self) {
        self.shared.failed.store(false, Ordering::Relaxed);
        self.shared.resets.fetch_add(1, Ordering::Relaxed);
    }
}

/// Converts a position to counts, saturating (a position far beyond any stroke cannot wrap).
fn to_counts(value: f64, counts_per_unit: f64) -> i32 {
    (value * counts_per_unit)
        .round()
        .clamp(f64::from(i32::MIN), f64::from(i32::MAX)) as i32
}

macro_rules! lifecycle {
    ($ty:ty, $name:expr) => {
        impl Lifecycle for $ty {
            fn name(&self) -> &'static str {
                $name(self)
            }
            fn state(&self) -> LifecycleState {
                self.link.state
            }
            fn configure(&mut self) -> Result<(), HardwareError> {
                self.sim.configure()?;
                let name = $name(self);
                self.link.transition(
                    name,
                    "configure",
                    LifecycleState::Unconfigured,
                    LifecycleState::Inactive,
                )
            }
            fn activate(&mut self) -> Result<(), HardwareError> {
                self.sim.activate()?;
                let name = $name(self);
                self.link.transition(
                    name,
                    "activate",
                    LifecycleState::Inactive,
                    LifecycleState::Active,
                )
            }
            fn deactivate(&mut self) -> Result<(), HardwareError> {
                // Inactive holds where it is: the drives quick-stop.
                self.link.shared.brakes.store(true, Ordering::Relaxed);
                self.sim.deactivate()?;
                let name = $name(self);
                self.link.transition(
                    name,
                    "deactivate",
                    LifecycleState::Active,
                    LifecycleState::Inactive,
                )
            }
            fn on_error(&mut self, _error: &DeviceError) {
                self.link.on_error();
            }
            fn reset(&mut self) -> Result<(), HardwareError> {
                self.link.reset();
                Ok(())
            }
        }
    };
}

/// The rods as four drives on a bus.
pub struct BusRods {
    link: DriveLink,
    counts_per_m: f64,
    newtons_per_permille: Option<f64>,
    /// The simulated rods, commanded alongside (the simulated world moves with the drives) and
    /// read for force when the drives do not measure it.
    sim: Box<dyn SpreaderRods + Send>,
}

impl BusRods {
    /// Rods on `link`, scaled as `device` says, with the simulated rods they stand in for.
    pub fn new(link: DriveLink, device: &BusDevice, sim: Box<dyn SpreaderRods + Send>) -> Self {
        Self {
            link,
            counts_per_m: device.counts_per_unit,
            newtons_per_permille: device.newtons_per_permille,
            sim,
        }
    }
}

lifecycle!(BusRods, |_: &BusRods| "rods");

impl SpreaderRods for BusRods {
    fn read(&mut self, t_s: f64) -> Result<[RodReading; LEGS], DeviceError> {
        let simulated = self.sim.read(t_s)?;
        if self.link.state != LifecycleState::Active {
            return Ok([RodReading::default(); LEGS]);
        }
        let counts_per_m = self.counts_per_m;
        let force_scale = self.newtons_per_permille;
        let samples = self.link.sample()?;
        Ok(std::array::from_fn(|i| RodReading {
            length_m: Some(f64::from(samples[i].position) / counts_per_m),
            force_n: match force_scale {
                Some(k) => f64::from(samples[i].current) * k,
                None => simulated[i].force_n,
            },
        }))
    }

    fn write(&mut self, t_s: f64, command: &[RodCommand; LEGS]) -> Result<(), DeviceError> {
        self.sim.write(t_s, command)?;
        if self.link.state == LifecycleState::Active {
            let k = self.counts_per_m;
            self.link
                .put(command.iter().map(|c| to_counts(c.length_m, k)));
        }
        Ok(())
    }
}

/// A positioned axis (slide, lift, slewing) as one drive on a bus.
pub struct BusAxis {
    name: &'static str,
    link: DriveLink,
    counts_per_unit: f64,
    sim: Box<dyn PositionedAxis + Send>,
}

impl BusAxis {
    /// The axis `name` on `link`, with the simulated axis it stands in for.
    pub fn new(
        name: &'static str,
        link: DriveLink,
        device: &BusDevice,
        sim: Box<dyn PositionedAxis + Send>,
    ) -> Self {
        Self {
            name,
            link,
            counts_per_unit: device.counts_per_unit,
            sim,
        }
    }
}

lifecycle!(BusAxis, |a: &BusAxis| a.name);

impl PositionedAxis for BusAxis {
    fn read(&mut self, t_s: f64) -> Result<AxisReading, DeviceError> {
        self.sim.read(t_s)?;
        if self.link.state != LifecycleState::Active {
            return Ok(AxisReading::default());
        }
        let k = self.counts_per_unit;
        let samples = self.link.sample()?;
        Ok(AxisReading {
            position_si: Some(f64::from(samples[0].position) / k),
        })
    }

    fn write(&mut self, t_s: f64, command: &AxisCommand) -> Result<(), DeviceError> {
        self.sim.write(t_s, command)?;
        if self.link.state == LifecycleState::Active {
            let k = self.counts_per_unit;
            self.link
                .put(std::iter::once(to_counts(command.position_si, k)));
        }
        Ok(())
    }
}

/// The safety I/O, passed through, telling every bus when the brakes go on and off: with the
/// brakes on, every drive is held by a quick stop.
pub struct BrakeTap {
    inner: Box<dyn SafetyIo + Send>,
    buses: Vec<Arc<Shared>>,
}

impl BrakeTap {
    /// Wraps `inner`.
    pub fn new(inner: Box<dyn SafetyIo + Send>, buses: Vec<Arc<Shared>>) -> Self {
        Self { inner, buses }
    }
}

impl Lifecycle for BrakeTap {
    fn name(&self) -> &'static str {
        self.inner.name()
    }
    fn state(&self) -> LifecycleState {
        self.inner.state()
    }
    fn configure(&mut self) -> Result<(), HardwareError> {
        self.inner.configure()
    }
    fn activate(&mut self) -> Result<(), HardwareError> {
        self.inner.activate()
    }
    fn deactivate(&mut self) -> Result<(), HardwareError> {
        for b in &self.buses {
            b.brakes.store(true, Ordering::Relaxed);
        }
        self.inner.deactivate()
    }
    fn on_error(&mut self, error: &DeviceError) {
        for b in &self.buses {
            b.failed.store(true, Ordering::Relaxed);
        }
        self.inner.on_error(error);
    }
    fn reset(&mut self) -> Result<(), HardwareError> {
        self.inner.reset()
    }
}

impl SafetyIo for BrakeTap {
    fn read(&mut self, t_s: f64) -> Result<SafetyReading, DeviceError> {
        self.inner.read(t_s)
    }
    fn write(&mut self, t_s: f64, brakes: bool) -> Result<(), DeviceError> {
        for b in &self.buses {
            b.brakes.store(brakes, Ordering::Relaxed);
        }
        self.inner.write(t_s, brakes)
    }
}

/// Stands in for a device while it is being moved into its bus device (never driven).
pub struct Placeholder;

impl Lifecycle for Placeholder {
    fn name(&self) -> &'static str {
        "placeholder"
    }
    fn state(&self) -> LifecycleState {
        LifecycleState::Unconfigured
    }
    fn configure(&mut self) -> Result<(), HardwareError> {
        Err(HardwareError::Unavailable {
            device: "placeholder",
            reason: "not a device".into(),
        })
    }
    fn activate(&mut self) -> Result<(), HardwareError> {
        self.configure()
    }
    fn deactivate(&mut self) -> Result<(), HardwareError> {
        self.configure()
    }
}

impl SpreaderRods for Placeholder {
    fn read(&mut self, _t_s: f64) -> Result<[RodReading; LEGS], DeviceError> {
        Err(DeviceError::Disconnected { drive: 1 })
    }
    fn write(&mut self, _t_s: f64, _command: &[RodCommand; LEGS]) -> Result<(), DeviceError> {
        Err(DeviceError::Disconnected { drive: 1 })
    }
}

impl PositionedAxis for Placeholder {
    fn read(&mut self, _t_s: f64) -> Result<AxisReading, DeviceError> {
        Err(DeviceError::Disconnected { drive: 1 })
    }
    fn write(&mut self, _t_s: f64, _command: &AxisCommand) -> Result<(), DeviceError> {
        Err(DeviceError::Disconnected { drive: 1 })
    }
}

impl SafetyIo for Placeholder {
    fn read(&mut self, _t_s: f64) -> Result<SafetyReading, DeviceError> {
        Err(DeviceError::Disconnected { drive: 1 })
    }
    fn write(&mut self, _t_s: f64, _brakes: bool) -> Result<(), DeviceError> {
        Err(DeviceError::Disconnected { drive: 1 })
    }
}
