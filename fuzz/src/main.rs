//! One AFL++ harness for every reader: `readers TARGET`, TARGET one of `nodrift3r::readers::TARGETS`, reads
//! the inputs afl-fuzz hands over (persistent mode) and feeds them to that reader. A panic aborts, which
//! afl-fuzz records as a crash.

fn main() {
    let target = std::env::args().nth(1).unwrap_or_default();
    if !nodrift3r::readers::TARGETS.contains(&target.as_str()) {
        eprintln!("usage: readers TARGET (one of {})", nodrift3r::readers::TARGETS.join(", "));
        std::process::exit(2);
    }
    afl::fuzz!(|data: &[u8]| {
        let _ = nodrift3r::readers::read(&target, data);
    });
}
