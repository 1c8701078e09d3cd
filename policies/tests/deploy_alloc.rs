//! `DeployPolicy::act` and `act_batch` make zero heap allocations per call (counting global allocator).
//!
//! The count is per thread: allocations of other threads (the test harness's, a loaded
//! machine's timers) made the process-wide count fail now and then under load.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

use ucnc_policies::{Architecture, DeployPolicy, Policy, PolicyConfig};

struct Counting;

thread_local! {
    static ALLOCS: Cell<usize> = const { Cell::new(0) };
}

fn count() {
    // `try_with`: the slot may be gone while the thread shuts down.
    let _ = ALLOCS.try_with(|c| c.set(c.get() + 1));
}

fn allocs() -> usize {
    ALLOCS.with(Cell::get)
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        count();
        System.alloc(l)
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        System.dealloc(p, l)
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, n: usize) -> *mut u8 {
        count();
        System.realloc(p, l, n)
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

#[test]
fn act_allocates_nothing() -> candle_core::Result<()> {
    for arch in Architecture::ALL {
        let cond = ucnc_policies::ConditioningSpec::discrete(
            vec![ucnc_policies::CondRange::new(1.6, 4.5)],
            vec![14],
        );
        let cfg = PolicyConfig::new(arch, 18, 4, cond);
        let p = Policy::new(&cfg, 1)?;
        let mut d = DeployPolicy::from_policy(&p)?;
        let obs = [0.3f32; 18];
        let mut a = [0f32; 4];
        d.act(&obs, &[3.0], &mut a)?; // warm-up (feature detection cache etc.)
        let before = allocs();
        for i in 0..1000 {
            d.act(&obs, &[1.6 + (i as f32) * 0.003], &mut a)?;
        }
        let after = allocs();
        assert_eq!(after - before, 0, "{arch} allocated");
        let (obs8, cond8, mut a8) = ([0.3f32; 8 * 18], [2.5f32; 8], [0f32; 8 * 4]);
        let before = allocs();
        for _ in 0..100 {
            d.act_batch(&obs8, &cond8, &mut a8)?;
        }
        assert_eq!(allocs() - before, 0, "{arch} act_batch allocated");
    }
    Ok(())
}
