//! [`ConfidenceGate`]: the CavePI autopilot's sonar rule (facts section 2): a reading with
//! confidence below 90 % is ignored and the previous good reading is kept.
//!
//! The same threshold is `AutopilotConfig::sonar_min_confidence_pct` in cavepi-control (a
//! reading at exactly the threshold is accepted there and here). The gate does not age
//! readings: the kept reading carries its own `t_s`, and the caller decides when it is stale.

use cavepi_core::messages::SonarReading;

/// The autopilot's threshold, percent: readings below it are ignored.
pub const DEFAULT_MIN_CONFIDENCE_PCT: u8 = 90;

/// What one [`ConfidenceGate::update`] decided.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GateOutcome {
    /// Whether the new reading was accepted.
    pub accepted: bool,
    /// The reading to use now: the new one if accepted, else the last accepted (if any).
    pub current: Option<SonarReading>,
}

/// Keeps the last reading whose confidence reached the threshold.
#[derive(Debug, Clone, PartialEq)]
pub struct ConfidenceGate {
    min_confidence_pct: u8,
    last_good: Option<SonarReading>,
    accepted: u64,
    rejected: u64,
}

impl Default for ConfidenceGate {
    fn default() -> Self {
        Self::new(DEFAULT_MIN_CONFIDENCE_PCT)
    }
}

impl ConfidenceGate {
    /// A gate accepting readings with `confidence_pct >= min_confidence_pct`.
    pub fn new(min_confidence_pct: u8) -> Self {
        Self { min_confidence_pct, last_good: None, accepted: 0, rejected: 0 }
    }

    /// The threshold, percent.
    pub fn min_confidence_pct(&self) -> u8 {
        self.min_confidence_pct
    }

    /// Whether `r` would be accepted.
    pub fn accepts(&self, r: &SonarReading) -> bool {
        r.confidence_pct >= self.min_confidence_pct
    }

    /// Offers a new reading.
    pub fn update(&mut self, r: SonarReading) -> GateOutcome {
        let accepted = self.accepts(&r);
        if accepted {
            self.last_good = Some(r);
            self.accepted += 1;
        } else {
            self.rejected += 1;
        }
        GateOutcome { accepted, current: self.last_good }
    }

    /// The last accepted reading.
    pub fn last_good(&self) -> Option<SonarReading> {
        self.last_good
    }

    /// Readings accepted so far.
    pub fn accepted_count(&self) -> u64 {
        self.accepted
    }

    /// Readings rejected so far.
    pub fn rejected_count(&self) -> u64 {
        self.rejected
    }
}
