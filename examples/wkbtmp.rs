use landing_sites::algo::outline::{to_wkb_on, Polygon};
fn main() {
    let mut polys = Vec::new();
    for i in 0..18855u32 {
        let n = 1 + (i % 13) as usize;
        let mut holes = Vec::new();
        for h in 0..n {
            let b = (h as u32) * 4;
            holes.push(vec![(b, i), (b, i + 1), (b + 1, i + 1), (b + 1, i)]);
        }
        let mut outer = Vec::new();
        for k in 0..40u32 {
            outer.push((k, i * 2));
        }
        polys.push(Polygon { outer, holes });
    }
    let gt = [0.0, 1.0, 0.0, 0.0, 0.0, -1.0];
    for t in [1, 2, 1, 2, 1, 2] {
        let s = std::time::Instant::now();
        let (w, a) = to_wkb_on(&polys, &gt, t);
        let e = s.elapsed();
        println!("threads {t}: {} bytes, area {a}, {:?}", w.len(), e);
        drop(w);
    }
}
