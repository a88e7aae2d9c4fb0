//! Named ways of making the learner itself compute wrong, for the parity tests
//! (`tests/dtr_parity.rs::the_checks_catch_the_bugs_they_are_for`): each is a branch at the
//! one place the bug would live, taken only while a test has switched it on. Without the
//! `test-support` feature [`active`] is `false` at compile time and every branch is gone.

/// A bug the parity checks must catch.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mutation {
    /// Adam's ε 1e-5 instead of PyTorch's 1e-8 (`optim::Adam`).
    AdamEpsilon,
    /// The actor's Q term weighed twice (λ = 2η; `dtr::trainer`).
    DoubleQWeight,
    /// Each window's returns-to-go taken one step late (`trajectories::Trajectories::batch`).
    ShiftedReturnsToGo,
    /// LayerNorm ε × 100 (`nn::dt`).
    LayerNormEpsilon,
    /// The softmax draw over candidates' Q at temperature 2 (`dtr::policy`).
    SoftmaxTemperature,
}

#[cfg(feature = "test-support")]
static ACTIVE: std::sync::Mutex<Option<Mutation>> = std::sync::Mutex::new(None);

/// Switches `m` on (or every mutation off, with `None`) for the whole process: tests that
/// use it run one at a time.
#[cfg(feature = "test-support")]
pub fn set(m: Option<Mutation>) {
    *ACTIVE.lock().unwrap_or_else(|p| p.into_inner()) = m;
}

/// Whether `m` is switched on.
#[inline]
pub fn active(m: Mutation) -> bool {
    #[cfg(feature = "test-support")]
    {
        *ACTIVE.lock().unwrap_or_else(|p| p.into_inner()) == Some(m)
    }
    #[cfg(not(feature = "test-support"))]
    {
        let _ = m;
        false
    }
}
