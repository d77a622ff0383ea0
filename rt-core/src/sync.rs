//! Internal shim: the atomics and interior-mutability cell used by [`crate::slot`]
//! and [`crate::spsc`].
//!
//! Normally these are `core::sync::atomic` and `core::cell::UnsafeCell`. Under
//! `--cfg loom` they become loom's model-checked versions, so the loom tests in
//! `rt-core/tests/loom_slot.rs` check the very code that ships (loom's
//! `UnsafeCell` also tracks every access and reports any data race).
//!
//! Loom's constructors are not `const`, so every constructor that is `const`
//! in a normal build is written with [`maybe_const!`], which drops the `const`
//! under `cfg(loom)`.

#[cfg(not(loom))]
pub(crate) use core::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
#[cfg(loom)]
pub(crate) use loom::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};

/// Declares a function `const` in a normal build and non-`const` under loom.
macro_rules! maybe_const {
    ($(#[$meta:meta])* $vis:vis fn $($rest:tt)*) => {
        #[cfg(not(loom))]
        $(#[$meta])* $vis const fn $($rest)*
        #[cfg(loom)]
        $(#[$meta])* $vis fn $($rest)*
    };
}
pub(crate) use maybe_const;

#[cfg(not(loom))]
type Inner<T> = core::cell::UnsafeCell<T>;
#[cfg(loom)]
type Inner<T> = loom::cell::UnsafeCell<T>;

/// An `UnsafeCell` whose accesses are scoped, so loom can track them.
pub(crate) struct Cell<T>(Inner<T>);

impl<T> Cell<T> {
    maybe_const! {
        /// A cell holding `value`.
        #[inline]
        pub(crate) fn new(value: T) -> Self {
            Self(Inner::new(value))
        }
    }

    /// Runs `f` with exclusive access to the contents.
    ///
    /// # Safety
    /// No other access (shared or exclusive) to this cell may overlap `f`.
    #[inline(always)]
    pub(crate) unsafe fn with_mut<R>(&self, f: impl FnOnce(&mut T) -> R) -> R {
        #[cfg(not(loom))]
        {
            // SAFETY: the caller guarantees exclusive access for the call.
            f(unsafe { &mut *self.0.get() })
        }
        #[cfg(loom)]
        {
            // SAFETY: as above; loom checks the claim.
            self.0.with_mut(|p| f(unsafe { &mut *p }))
        }
    }

    /// Runs `f` with shared access to the contents.
    ///
    /// # Safety
    /// No exclusive access to this cell may overlap `f`.
    #[inline(always)]
    pub(crate) unsafe fn with<R>(&self, f: impl FnOnce(&T) -> R) -> R {
        #[cfg(not(loom))]
        {
            // SAFETY: the caller guarantees no concurrent writer for the call.
            f(unsafe { &*self.0.get() })
        }
        #[cfg(loom)]
        {
            // SAFETY: as above; loom checks the claim.
            self.0.with(|p| f(unsafe { &*p }))
        }
    }

    /// A shared borrow of the contents that outlives this call: the access
    /// lasts until `guard` is released (or reused, or dropped). Under loom the
    /// guard is what tells the checker how long the access lasts; in a normal
    /// build it is zero-sized and does nothing.
    ///
    /// # Safety
    /// No exclusive access to this cell may happen until the returned
    /// reference is dead and `guard` has been released.
    #[inline(always)]
    pub(crate) unsafe fn borrow<'a>(&'a self, guard: &mut ReadGuard<T>) -> &'a T {
        #[cfg(not(loom))]
        {
            let _ = guard;
            // SAFETY: the caller guarantees no writer while the borrow lives.
            unsafe { &*self.0.get() }
        }
        #[cfg(loom)]
        {
            guard.release();
            let ptr = self.0.get();
            // SAFETY: as above; the access stays registered with loom until
            // the guard drops the `ConstPtr`.
            let r: &'a T = unsafe { &*(ptr.deref() as *const T) };
            guard.0 = Some(ptr);
            r
        }
    }
}

/// Marks how long a [`Cell::borrow`] lasts (zero-sized outside loom).
#[cfg(not(loom))]
pub(crate) struct ReadGuard<T>(core::marker::PhantomData<fn() -> T>);
/// Marks how long a [`Cell::borrow`] lasts (zero-sized outside loom).
#[cfg(loom)]
pub(crate) struct ReadGuard<T>(Option<loom::cell::ConstPtr<T>>);

impl<T> ReadGuard<T> {
    maybe_const! {
        /// A guard that holds no access.
        #[inline]
        pub(crate) fn new() -> Self {
            #[cfg(not(loom))]
            {
                Self(core::marker::PhantomData)
            }
            #[cfg(loom)]
            {
                Self(None)
            }
        }
    }

    /// Ends the access this guard holds, if any.
    #[inline(always)]
    pub(crate) fn release(&mut self) {
        #[cfg(loom)]
        {
            self.0 = None;
        }
    }
}

/// Aligns its contents to 128 bytes, so that data written by one side never
/// shares a cache line (or the adjacent-line prefetch pair on x86) with data
/// written by the other.
#[repr(align(128))]
pub(crate) struct CachePadded<T>(pub(crate) T);

impl<T> core::ops::Deref for CachePadded<T> {
    type Target = T;
    #[inline(always)]
    fn deref(&self) -> &T {
        &self.0
    }
}
