//! `Policy::act` and `Policy::mean` make no heap allocation per call, also when they return
//! an error (counting global allocator, per thread).

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

use ucnc_deploy::{OutOfRange, Policy};

struct Counting;

thread_local! {
    static ALLOCS: Cell<usize> = const { Cell::new(0) };
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        let _ = ALLOCS.try_with(|c| c.set(c.get() + 1));
        // SAFETY: forwarded unchanged to the system allocator.
        unsafe { System.alloc(l) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        // SAFETY: `p` came from `System.alloc` with layout `l`.
        unsafe { System.dealloc(p, l) }
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, n: usize) -> *mut u8 {
        let _ = ALLOCS.try_with(|c| c.set(c.get() + 1));
        // SAFETY: as above.
        unsafe { System.realloc(p, l, n) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

static DEFAULT: &[u8] = include_bytes!(concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/../racing/assets/default/policy.safetensors"
));

#[test]
fn act_and_mean_allocate_nothing() {
    let mut p = Policy::from_bytes(DEFAULT).expect("policy");
    let obs = [0.3f32; 46];
    let mut a = [0f32; 4];
    p.act(&obs, &[3.0], &mut a).expect("warm-up");
    let before = ALLOCS.with(Cell::get);
    for i in 0..1000 {
        let z = 1.0 + i as f32 * 0.005; // in and out of [1.6, 4.5]
        p.act(&obs, &[z], &mut a).expect("act");
        p.mean(&obs, &[z], &mut a).expect("mean");
        assert!(p.act(&[f32::NAN; 46], &[z], &mut a).is_err());
        assert!(p.act(&obs[..45], &[z], &mut a).is_err());
    }
    p.set_out_of_range(OutOfRange::Error);
    assert!(p.act(&obs, &[9.0], &mut a).is_err());
    assert_eq!(ALLOCS.with(Cell::get) - before, 0);
}
