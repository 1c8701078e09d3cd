//! Runs the `ucnc-deploy` forward of the shipped default policy (film*-c, 46 observations,
//! one knob, 4 actions; embedded with `include_bytes!`) on fixed inputs on a Cortex-M4F and
//! prints the actions over semihosting, as `f32` bits in hex and as decimals, then exits
//! QEMU. `deploy/tests/qemu.rs` builds it, runs it in `qemu-system-arm -machine mps2-an386`
//! and compares every printed bit with the host's forward.
//!
//! Output, one line per row `r` (`act`: the checked call, knob clamped to its range and
//! action to [-1, 1]; `mean`: the raw network output):
//! `row r knob <bits> act <4 x bits> mean <4 x bits> | act <4 decimals> mean <4 decimals>`,
//! then `err <name>: <message>` lines for inputs `act` refuses, `slew [<bits>, ...]` (the knob
//! flown through a `SlewLimit` at each step of `inputs::SLEW_ASKED`), and `done`.

#![no_std]
#![no_main]

extern crate alloc;

use core::alloc::{GlobalAlloc, Layout};
use core::mem::MaybeUninit;
use core::sync::atomic::{AtomicUsize, Ordering};

use cortex_m_rt::entry;
use cortex_m_semihosting::{debug, hprintln};
use embedded_alloc::LlffHeap as Heap;
use panic_semihosting as _;
use ucnc_deploy::{OutOfRange, Policy, SlewLimit};

mod inputs;

/// The policy file, in flash.
static POLICY: &[u8] = include_bytes!("../../../racing/assets/default/policy.safetensors");

/// Heap for the loaded weights (transposed and padded) and the forward's buffers; the load
/// also allocates temporarily while parsing the header (peak 139 396 bytes for the shipped
/// default, 136 604 in use after it: its MLP FiLM generator is 8 512 of its 31 780 numbers).
const HEAP_SIZE: usize = 160 * 1024;

static HEAP: Heap = Heap::empty();

/// The heap's largest use so far, in bytes.
static PEAK: AtomicUsize = AtomicUsize::new(0);

/// [`HEAP`], recording its peak use.
struct Tracking;

// SAFETY: forwards every call unchanged to `HEAP`, a valid allocator.
unsafe impl GlobalAlloc for Tracking {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        // SAFETY: the caller's contract, passed on.
        let p = unsafe { HEAP.alloc(layout) };
        PEAK.fetch_max(HEAP.used(), Ordering::Relaxed);
        p
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: `ptr` came from `alloc` above with `layout`.
        unsafe { HEAP.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static ALLOCATOR: Tracking = Tracking;

#[entry]
fn main() -> ! {
    {
        static mut HEAP_MEM: [MaybeUninit<u8>; HEAP_SIZE] = [MaybeUninit::uninit(); HEAP_SIZE];
        // SAFETY: called once, before any allocation; `HEAP_MEM` is used by nothing else.
        unsafe { HEAP.init(core::ptr::addr_of_mut!(HEAP_MEM) as usize, HEAP_SIZE) }
    }
    let code = match run() {
        Ok(()) => debug::EXIT_SUCCESS,
        Err(e) => {
            hprintln!("error: {}", e);
            debug::EXIT_FAILURE
        }
    };
    debug::exit(code);
    loop {
        cortex_m::asm::nop();
    }
}

fn run() -> Result<(), ucnc_deploy::Error> {
    let mut p = Policy::from_bytes(POLICY)?;
    const N: usize = 46;
    const A: usize = 4;
    hprintln!(
        "ucnc-deploy firmware: {} obs {} knobs {} actions {} kernel {:?} heap: {} bytes in use after loading, peak {}, size {}",
        p.architecture(),
        p.obs_dim(),
        p.cond_dim(),
        p.action_dim(),
        p.kernel(),
        HEAP.used(),
        PEAK.load(Ordering::Relaxed),
        HEAP_SIZE
    );
    let (mean, std) = p.obs_normalizer();
    let mut obs = [[0f32; N]; inputs::ROWS];
    for (r, row) in obs.iter_mut().enumerate() {
        for (i, o) in row.iter_mut().enumerate() {
            *o = inputs::observation(r, i, mean[i], std[i]);
        }
    }
    for (r, (o, &z)) in obs.iter().zip(&inputs::KNOBS).enumerate() {
        let (mut a, mut m) = ([0f32; A], [0f32; A]);
        p.act(o, &[z], &mut a)?;
        p.mean(o, &[z], &mut m)?;
        let b = |v: &[f32; A]| v.map(f32::to_bits);
        let (ab, mb) = (b(&a), b(&m));
        hprintln!(
            "row {} knob {:08x} act {:08x} {:08x} {:08x} {:08x} mean {:08x} {:08x} {:08x} {:08x} | act {} {} {} {} mean {} {} {} {}",
            r, z.to_bits(), ab[0], ab[1], ab[2], ab[3], mb[0], mb[1], mb[2], mb[3],
            a[0], a[1], a[2], a[3], m[0], m[1], m[2], m[3]
        );
    }
    let mut a = [0f32; A];
    let mut nan_obs = obs[0];
    nan_obs[5] = f32::NAN;
    let refused = [
        ("nan-observation", p.act(&nan_obs, &[3.0], &mut a)),
        ("infinite-knob", p.act(&obs[0], &[f32::INFINITY], &mut a)),
        ("short-observation", p.act(&obs[0][..N - 1], &[3.0], &mut a)),
        ("two-knobs", p.act(&obs[0], &[3.0, 3.0], &mut a)),
    ];
    for (name, r) in refused {
        match r {
            Err(e) => hprintln!("err {}: {}", name, e),
            Ok(()) => hprintln!("err {}: accepted", name),
        }
    }
    p.set_out_of_range(OutOfRange::Error);
    match p.act(&obs[0], &[5.0], &mut a) {
        Err(e) => hprintln!("err knob-out-of-range: {}", e),
        Ok(()) => hprintln!("err knob-out-of-range: accepted"),
    }
    let mut slew = SlewLimit::symmetric(inputs::SLEW_RATE)?;
    let mut flown = [0u32; inputs::SLEW_ASKED.len()];
    for (k, (&asked, f)) in inputs::SLEW_ASKED.iter().zip(flown.iter_mut()).enumerate() {
        *f = slew.apply(k as f64 * inputs::SLEW_DT_S, asked).to_bits();
    }
    hprintln!("slew {:08x?}", flown);
    hprintln!("done");
    Ok(())
}
