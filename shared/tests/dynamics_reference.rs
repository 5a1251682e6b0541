mod common;
use common::Case;
#[test]
fn print_names() {
    for name in ["dyn_arm_N5", "dyn_arm_N20", "dyn_pend_N5", "dyn_pend_N20"] {
        let Some(c) = Case::load(name) else { return };
        println!("{name}");
        for n in c.names() {
            let s = c.shape(n);
            if c.array(n).len() == 1 { println!("  {n} = {}", c.scalar(n)); } else { println!("  {n} {:?}", s); }
        }
    }
}
