//! The unit tests' random numbers: Marsaglia's xorshift64, reproducible from its seed.

/// The generator from `seed` (non-zero): each call the next 64-bit state.
pub(crate) fn xorshift(seed: u64) -> impl FnMut() -> u64 {
    let mut state = seed;
    move || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        state
    }
}
