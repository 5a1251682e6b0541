//! Shared by the benches that print the GPS reference code's timings beside ours.
/// Where the reference timings printed beside ours come from (they are figures recorded once,
/// not measured in this run).
pub const REFERENCE_SOURCE: &str = "Reference timings: the GPS reference code (cbfinn/gps 82fa6cc, \
numpy with OpenBLAS, 1 thread, min of 7) on its cases, as recorded in \
../shared/reference/README.md for a 2-core machine of this kind; they were not measured in this \
run or side by side with it. A side-by-side run of the reference on this machine (reported in issue 13) measured the \
arm's LQR backward pass 20x slower than ours, against the 26x these figures give.";
