//! HalfAndHalf: the expert splits 2 and 4 cubes equally, cubes in a box are hidden, and once
//! the side cubes are gone the pattern asks for different boxes from the same-looking table.

use arrow::array::AsArray;
use arrow::datatypes::Int64Type;
use wksp_operators::tasks::half_and_half::{HalfAndHalf, HalfAndHalfConfig};
use wksp_operators::tasks::manipulation::{StationConfig, record};
use wksp_operators::tasks::{Outcome, Task};

fn task(starts: Vec<usize>) -> HalfAndHalf {
    HalfAndHalf::new(HalfAndHalfConfig { starts, max_steps: 700, station: StationConfig { image_size: 24, ..Default::default() } }).unwrap()
}

#[test]
fn the_expert_splits_two_and_four_cubes_and_the_pattern_needs_memory() {
    let mut next_with_two_on_table = Vec::new();
    for n in [2, 4] {
        let task = task(vec![n]);
        let mut env = task.reset(11);
        let (frames, outcome) = record(&mut env, &task.schema(), 0, 700, task.fps()).unwrap();
        assert_eq!(outcome, Outcome::Success, "{n} cubes");
        assert_eq!(env.in_boxes(), [n / 2, n / 2]);
        let col = |name: &str| frames.column_by_name(name).unwrap().as_primitive::<Int64Type>().clone();
        let (left, right, next) = (col("privileged.in_left"), col("privileged.in_right"), col("privileged.next_box"));
        // The first frame where exactly two cubes (the middle column) are left on the table.
        let t = (0..frames.num_rows()).find(|&t| n as i64 - left.value(t) - right.value(t) == 2).unwrap();
        next_with_two_on_table.push(next.value(t));
    }
    assert_eq!(next_with_two_on_table, vec![0, 1], "2 cubes: left first; 4 cubes: right first");
}

#[test]
fn bad_starts_are_rejected() {
    let e = HalfAndHalf::new(HalfAndHalfConfig { starts: vec![3], ..Default::default() }).unwrap_err();
    assert!(e.to_string().contains("starts"), "{e}");
}
