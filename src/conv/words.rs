//! The vector kernels' one cast: a prepared form (`i64` words, [`super::PreparedLayer`]) seen
//! as the narrower integers its packed weights and constants are, the same bytes borrowed for
//! as long as the words.

/// An integer type every bit pattern of which is a value, whose size divides 8 and whose
/// alignment divides `i64`'s: what a prepared form's words may be seen as.
pub(crate) trait Narrow: Copy + sealed::Sealed {}

mod sealed {
    pub trait Sealed {}
}

macro_rules! narrow {
    ($($t:ty),*) => {
        $(
            impl sealed::Sealed for $t {}
            impl Narrow for $t {}
        )*
    };
}

narrow!(i8, i16, i32);

/// How many `T` one `i64` word holds, checked at compile time for every `T` used.
const fn per_word<T: Narrow>() -> usize {
    let size = core::mem::size_of::<T>();
    assert!(
        size > 0 && 8 % size == 0 && core::mem::align_of::<T>() <= core::mem::align_of::<i64>()
    );
    8 / size
}

/// `words` as `T`s: the same bytes, `8 / size_of::<T>()` values a word.
#[inline(always)]
pub(crate) fn view<T: Narrow>(words: &[i64]) -> &[T] {
    let n = const { per_word::<T>() };
    // SAFETY: `T`'s alignment divides `i64`'s and its size divides 8 (checked by `per_word` at
    // compile time), every bit pattern is a `T` (`Narrow` is sealed to plain integers), and
    // the view covers exactly the bytes of `words`, borrowed for as long as `words`.
    unsafe { core::slice::from_raw_parts(words.as_ptr().cast::<T>(), words.len() * n) }
}

/// [`view`] of words written through it.
#[inline(always)]
pub(crate) fn view_mut<T: Narrow>(words: &mut [i64]) -> &mut [T] {
    let n = const { per_word::<T>() };
    // SAFETY: as `view`, with the unique borrow carried over.
    unsafe { core::slice::from_raw_parts_mut(words.as_mut_ptr().cast::<T>(), words.len() * n) }
}

/// The `i64` words wholly inside `bytes` (a caller's scratch): the bytes before the first
/// 8-aligned address and after the last whole word are left out, at most 7 each. The words
/// are the bytes themselves, borrowed for as long as `bytes`; an unprepared run packs layer
/// forms into them (`crate::prepare::packing_len`).
pub(crate) fn words_in(bytes: &mut [i8]) -> &mut [i64] {
    // SAFETY: every bit pattern of 8 bytes is an `i64`, and `align_to_mut` returns only the
    // aligned middle, exactly covering bytes of `bytes`, borrowed for as long as it.
    unsafe { bytes.align_to_mut::<i64>() }.1
}
