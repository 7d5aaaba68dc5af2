//! Run-time choice of the instruction set for the hot loops: each is written
//! once as plain Rust that the compiler vectorises, and compiled three times
//! (AVX-512BW, AVX2, baseline x86-64 / other targets) behind one dispatcher.

/// The widest instruction set this CPU has that the kernels are built for.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum Level {
    Avx512,
    Avx2,
    Generic,
}

thread_local! {
    /// A level forced on this thread (tests compare the kernels' bits).
    static FORCED: std::cell::Cell<Option<Level>> = const { std::cell::Cell::new(None) };
}

impl Level {
    /// The level for a pass started on this thread.
    pub fn detect() -> Self {
        if let Some(level) = FORCED.with(std::cell::Cell::get) {
            return level;
        }
        Self::best()
    }

    fn best() -> Self {
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx512bw")
                && std::arch::is_x86_feature_detected!("avx512vl")
            {
                return Level::Avx512;
            }
            if std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("popcnt")
            {
                return Level::Avx2;
            }
        }
        Level::Generic
    }

    /// Whether this CPU can run the level's kernels.
    #[cfg(test)]
    pub fn available(self) -> bool {
        matches!(
            (self, Self::best()),
            (Level::Generic, _) | (_, Level::Avx512) | (Level::Avx2, Level::Avx2)
        )
    }
}

/// Runs `f` with passes started on this thread using `level`.
#[cfg(test)]
pub fn with_level<T>(level: Level, f: impl FnOnce() -> T) -> T {
    FORCED.with(|c| c.set(Some(level)));
    let out = f();
    FORCED.with(|c| c.set(None));
    out
}

/// `multiversion!(fn name(args) -> ret = body;)` defines `name(level, args)`
/// calling `body` (an `#[inline(always)]` function) compiled for `level`.
macro_rules! multiversion {
    ($vis:vis fn $name:ident($($arg:ident : $ty:ty),* $(,)?) $(-> $ret:ty)? = $body:path;) => {
        #[allow(clippy::too_many_arguments)]
        $vis fn $name(level: $crate::sgm::simd::Level, $($arg: $ty),*) $(-> $ret)? {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx2,fma,bmi1,bmi2,popcnt,lzcnt")]
                #[allow(clippy::too_many_arguments)]
                fn avx512($($arg: $ty),*) $(-> $ret)? { $body($($arg),*) }
                #[target_feature(enable = "avx2,fma,bmi1,bmi2,popcnt,lzcnt")]
                #[allow(clippy::too_many_arguments)]
                fn avx2($($arg: $ty),*) $(-> $ret)? { $body($($arg),*) }
                match level {
                    // SAFETY: `Level::detect` found these features on this CPU.
                    $crate::sgm::simd::Level::Avx512 => return unsafe { avx512($($arg),*) },
                    // SAFETY: as above.
                    $crate::sgm::simd::Level::Avx2 => return unsafe { avx2($($arg),*) },
                    $crate::sgm::simd::Level::Generic => {}
                }
            }
            #[allow(unreachable_code)]
            $body($($arg),*)
        }
    };
}
pub(super) use multiversion;
