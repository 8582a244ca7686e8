//! The interrupt check every long-running entry point takes.

/// An interrupt check: called now and then on the calling thread; `true` means stop (the
/// kernel then returns [`crate::Error::Interrupted`]).
pub type Interrupt<'a> = &'a dyn Fn() -> bool;

/// An interrupt check that never stops.
pub fn never() -> bool {
    false
}
