//! `torch.argsort(x, descending=True)` on CPU, tie order included.
//!
//! For floating-point keys torch's unstable CPU sort is libstdc++'s `std::sort` (introsort:
//! median-of-three quicksort, heapsort below the depth limit, final insertion sort with
//! threshold 16) over (value, index) pairs with the comparator `KeyValueCompDesc`
//! (NaN first, then larger first). Reproducing it makes exactly tied weights come out in
//! the reference's order, so RANSAC hypotheses pick the same cells.

type Pair = (f64, usize);

const THRESHOLD: usize = 16;

/// KeyValueCompDesc: does `a` sort before `b`?
fn before(a: f64, b: f64) -> bool {
    (a.is_nan() && !b.is_nan()) || a > b
}

/// Indices that sort `values` descending, in torch's (unstable, deterministic) order.
pub fn argsort_descending(values: &[f64]) -> Vec<usize> {
    let mut v: Vec<Pair> = values.iter().copied().zip(0..).collect();
    std_sort(&mut v);
    v.into_iter().map(|(_, i)| i).collect()
}

fn std_sort(v: &mut [Pair]) {
    let n = v.len();
    if n < 2 {
        return;
    }
    introsort_loop(v, 0, n, 2 * (usize::BITS - 1 - n.leading_zeros()) as usize);
    if n > THRESHOLD {
        insertion_sort(v, 0, THRESHOLD);
        for i in THRESHOLD..n {
            unguarded_linear_insert(v, i);
        }
    } else {
        insertion_sort(v, 0, n);
    }
}

fn introsort_loop(v: &mut [Pair], first: usize, mut last: usize, mut depth: usize) {
    while last - first > THRESHOLD {
        if depth == 0 {
            heap_sort(v, first, last);
            return;
        }
        depth -= 1;
        let mid = first + (last - first) / 2;
        move_median_to_first(v, first, first + 1, mid, last - 1);
        let cut = unguarded_partition(v, first + 1, last, first);
        introsort_loop(v, cut, last, depth);
        last = cut;
    }
}

fn move_median_to_first(v: &mut [Pair], result: usize, a: usize, b: usize, c: usize) {
    let lt = |i: usize, j: usize| before(v[i].0, v[j].0);
    let pick = if lt(a, b) {
        if lt(b, c) {
            b
        } else if lt(a, c) {
            c
        } else {
            a
        }
    } else if lt(a, c) {
        a
    } else if lt(b, c) {
        c
    } else {
        b
    };
    v.swap(result, pick);
}

fn unguarded_partition(v: &mut [Pair], mut first: usize, mut last: usize, pivot: usize) -> usize {
    loop {
        while before(v[first].0, v[pivot].0) {
            first += 1;
        }
        last -= 1;
        while before(v[pivot].0, v[last].0) {
            last -= 1;
        }
        if first >= last {
            return first;
        }
        v.swap(first, last);
        first += 1;
    }
}

fn unguarded_linear_insert(v: &mut [Pair], mut last: usize) {
    let val = v[last];
    let mut next = last - 1;
    while before(val.0, v[next].0) {
        v[last] = v[next];
        last = next;
        next -= 1;
    }
    v[last] = val;
}

fn insertion_sort(v: &mut [Pair], first: usize, last: usize) {
    for i in first + 1..last {
        if before(v[i].0, v[first].0) {
            let val = v[i];
            v.copy_within(first..i, first + 1);
            v[first] = val;
        } else {
            unguarded_linear_insert(v, i);
        }
    }
}

/// libstdc++ `__adjust_heap` (+ `__push_heap`) on the heap v[first..first+len].
fn adjust_heap(v: &mut [Pair], first: usize, mut hole: usize, len: usize, val: Pair) {
    let top = hole;
    let mut child = hole;
    while child < (len - 1) / 2 {
        child = 2 * (child + 1);
        if before(v[first + child].0, v[first + child - 1].0) {
            child -= 1;
        }
        v[first + hole] = v[first + child];
        hole = child;
    }
    if len.is_multiple_of(2) && child == (len - 2) / 2 {
        child = 2 * (child + 1);
        v[first + hole] = v[first + child - 1];
        hole = child - 1;
    }
    while hole > top {
        let parent = (hole - 1) / 2;
        if !before(v[first + parent].0, val.0) {
            break;
        }
        v[first + hole] = v[first + parent];
        hole = parent;
    }
    v[first + hole] = val;
}

/// `__partial_sort(first, last, last)`: make_heap then sort_heap.
fn heap_sort(v: &mut [Pair], first: usize, mut last: usize) {
    let len = last - first;
    if len >= 2 {
        let mut parent = (len - 2) / 2;
        loop {
            let val = v[first + parent];
            adjust_heap(v, first, parent, len, val);
            if parent == 0 {
                break;
            }
            parent -= 1;
        }
    }
    while last - first > 1 {
        last -= 1;
        let val = v[last];
        v[last] = v[first];
        adjust_heap(v, first, 0, last - first, val);
    }
}
