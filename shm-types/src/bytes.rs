//! A sample as bytes, for carrying it beyond shared memory (`manikin bridge --zenoh`): the bytes
//! of the `#[repr(C)]` value, exactly as iceoryx2 holds it, read back on the other host only when
//! their length is the type's size. Every payload of this crate is plain data whose padding is
//! spelled out as `reserved` fields and which holds no `bool`, `enum` or pointer, so a value has
//! no uninitialised byte and any bytes of the right length are a value of the type (one that
//! [`crate::validate`] may still refuse). Both hosts must share the byte order and the schema
//! version (the bridge names the `type_name` in the key it publishes on).

use crate::{AvatarState, Diagnostics, MocapFrame};

mod sealed {
    pub trait Sealed {}
}

/// The payloads that may cross hosts as bytes.
///
/// # Safety
/// Implemented only for `#[repr(C)]` types without padding, pointers, `bool` or `enum`: every
/// byte of a value is initialised and every byte string of the type's size is a valid value.
pub unsafe trait Plain: Copy + sealed::Sealed + 'static {}

impl sealed::Sealed for MocapFrame {}
impl sealed::Sealed for AvatarState {}
impl sealed::Sealed for Diagnostics {}
// SAFETY: u64/u32/f64 fields and arrays of `TrackedPoint` (u32, u32, Pose of f64, f64), no
// padding (sizes pinned in `tests::sizes_and_alignments_are_pinned` and below).
unsafe impl Plain for MocapFrame {}
// SAFETY: u64/u32 fields, arrays of `PointState` (u32, u32, f64s) and of `Pose`; no padding.
unsafe impl Plain for AvatarState {}
// SAFETY: u64/u32/f64/u8 fields, `Percentiles` and `RejectCounts` (f64, u64); the four u8 and
// the u32 `reserved` fill the last 8 bytes, so no padding.
unsafe impl Plain for Diagnostics {}

/// The bytes of `v`.
pub fn as_bytes<T: Plain>(v: &T) -> &[u8] {
    // SAFETY: `T: Plain` has no uninitialised byte; the slice borrows `v` for its lifetime.
    unsafe { core::slice::from_raw_parts((v as *const T).cast::<u8>(), core::mem::size_of::<T>()) }
}

/// The value whose bytes are `b`; `None` when `b` is not exactly the type's size.
pub fn from_bytes<T: Plain>(b: &[u8]) -> Option<T> {
    if b.len() != core::mem::size_of::<T>() {
        return None;
    }
    // SAFETY: the length is the type's size, any bytes are a valid `T: Plain`, and
    // `read_unaligned` does not need `b` to be aligned.
    Some(unsafe { core::ptr::read_unaligned(b.as_ptr().cast::<T>()) })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{PointState, TrackedPoint};
    use core::mem::size_of;

    // No padding: each size is the sum of its fields' sizes.
    #[test]
    fn the_plain_types_have_no_padding() {
        assert_eq!(size_of::<TrackedPoint>(), 4 + 4 + 56 + 6 * 8 + 8);
        assert_eq!(
            size_of::<MocapFrame>(),
            4 * 8 + 4 + 4 + 16 * size_of::<TrackedPoint>()
        );
        assert_eq!(size_of::<PointState>(), 4 + 4 + 56 + 6 * 8 + 6 * 8 + 4 * 8);
        assert_eq!(
            size_of::<AvatarState>(),
            6 * 8 + 4 * 4 + 8 * size_of::<PointState>() + 64 * 56
        );
        // 4 u64, 2 u32, 2 f64, 3 u64, 2 Percentiles, u64, RejectCounts, 8 u64 (v3: the pool's
        // two), 6 f64, 7 u64 (v4: the priority's γ, tank and floor events, 2 f64 and a u64 among
        // them), 4 u8, u32.
        assert_eq!(
            size_of::<Diagnostics>(),
            32 + 8 + 16 + 24 + 64 + 8 + 40 + 64 + 48 + 56 + 24 + 4 + 4
        );
    }

    #[test]
    fn bytes_round_trip_and_a_wrong_length_is_refused() {
        let mut f = MocapFrame {
            seq: 7,
            session: 99,
            count: 1,
            ..MocapFrame::default()
        };
        f.points[0].weight = 0.5;
        let b = as_bytes(&f);
        assert_eq!(b.len(), size_of::<MocapFrame>());
        assert_eq!(from_bytes::<MocapFrame>(b), Some(f));
        // Unaligned bytes read back too.
        let mut shifted = [0u8; size_of::<MocapFrame>() + 1];
        shifted[1..].copy_from_slice(b);
        assert_eq!(from_bytes::<MocapFrame>(&shifted[1..]), Some(f));
        assert_eq!(from_bytes::<MocapFrame>(&b[1..]), None);
        assert_eq!(from_bytes::<AvatarState>(b), None);
        let d = Diagnostics {
            seq: 3,
            mocap_connected: 1,
            ..Diagnostics::default()
        };
        assert_eq!(from_bytes::<Diagnostics>(as_bytes(&d)), Some(d));
    }
}
