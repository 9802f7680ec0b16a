//! Geometry cache: hits on repeated frames, misses on changes, LRU order and capacity, reset.

use candle_core::{DType, Device, Tensor};
use strata_vla::{dhash, CacheEvent, CacheKeyConfig, GeometryCache};

fn frame(seed: u64) -> Tensor {
    // Smooth, seed-dependent gradients so different seeds hash differently.
    let (h, w) = (48usize, 64usize);
    let mut v = Vec::with_capacity(3 * h * w);
    for c in 0..3 {
        for y in 0..h {
            for x in 0..w {
                let t = ((x as f64 * (1.0 + seed as f64 * 0.37)).sin()
                    + (y as f64 * 0.21 * (seed as f64 + 1.0) + c as f64).cos())
                    * 0.25
                    + 0.5;
                v.push(t as f32);
            }
        }
    }
    Tensor::from_vec(v, (1, 3, h, w), &Device::Cpu).unwrap()
}

fn memory(tag: f32) -> Tensor {
    Tensor::full(tag, (1, 4, 2), &Device::Cpu).unwrap()
}

#[test]
fn repeated_frames_hit_and_changed_frames_miss() {
    let a = dhash(&frame(1)).unwrap();
    let b = dhash(&frame(2)).unwrap();
    assert_ne!(a, b);
    // Sensor noise well below the box averages' differences keeps the key.
    let noisy =
        (frame(1) + Tensor::rand(-0.002f32, 0.002, (1, 3, 48, 64), &Device::Cpu).unwrap()).unwrap();
    assert_eq!(dhash(&noisy).unwrap(), a);
    // uint8 HWC frames hash like their float CHW version.
    let u8hwc = (frame(1) * 255.0)
        .unwrap()
        .round()
        .unwrap()
        .permute((0, 2, 3, 1))
        .unwrap()
        .to_dtype(DType::U8)
        .unwrap();
    assert_eq!(dhash(&u8hwc).unwrap().len(), 1);

    let mut cache = GeometryCache::new(8);
    let mut computed = 0;
    let mut step = |key: Vec<u64>, tag: f32, cache: &mut GeometryCache| {
        cache
            .get_or_compute(key, || {
                computed += 1;
                Ok(memory(tag))
            })
            .unwrap()
    };
    assert_eq!(step(a.clone(), 1.0, &mut cache).1, CacheEvent::Miss);
    let (m, ev) = step(a.clone(), 9.0, &mut cache);
    assert_eq!(ev, CacheEvent::Hit);
    // The stored memory comes back, not a recomputation.
    assert_eq!(m.flatten_all().unwrap().to_vec1::<f32>().unwrap()[0], 1.0);
    assert_eq!(step(b.clone(), 2.0, &mut cache).1, CacheEvent::Miss);
    cache.record_bypass();
    assert_eq!(computed, 2);
    let s = cache.stats();
    assert_eq!(
        (s.steps, s.active_steps, s.hits, s.writes, s.router_skips),
        (4, 3, 1, 2, 1)
    );
    assert!((s.hit_rate() - 1.0 / 3.0).abs() < 1e-12);
    assert!((s.write_rate() - 2.0 / 3.0).abs() < 1e-12);
    assert!((s.skip_rate() - 0.5).abs() < 1e-12);
    assert_eq!(s.peak_entries, 2);
    assert_eq!(s.resident_bytes, 2 * 8 * 4);
}

#[test]
fn lru_order_capacity_and_reset() {
    let mut cache = GeometryCache::new(3);
    let get = |cache: &mut GeometryCache, k: u64| {
        cache
            .get_or_compute(vec![k], || Ok(memory(k as f32)))
            .unwrap()
            .1
    };
    for k in [1, 2, 3] {
        assert_eq!(get(&mut cache, k), CacheEvent::Miss);
    }
    // Touch 1: now 2 is the least recently used.
    assert_eq!(get(&mut cache, 1), CacheEvent::Hit);
    assert_eq!(get(&mut cache, 4), CacheEvent::Miss);
    let keys: Vec<u64> = cache.keys().map(|k| k[0]).collect();
    assert_eq!(keys, [3, 1, 4]);
    assert_eq!(get(&mut cache, 2), CacheEvent::Miss, "2 was evicted");
    assert_eq!(cache.len(), 3);
    assert_eq!(cache.stats().peak_entries, 3);
    // Multi-view keys must match in every view and in order.
    assert_eq!(
        cache
            .get_or_compute(vec![7, 8], || Ok(memory(0.0)))
            .unwrap()
            .1,
        CacheEvent::Miss
    );
    assert_eq!(
        cache
            .get_or_compute(vec![8, 7], || Ok(memory(0.0)))
            .unwrap()
            .1,
        CacheEvent::Miss
    );
    assert_eq!(
        cache
            .get_or_compute(vec![7, 8], || Ok(memory(0.0)))
            .unwrap()
            .1,
        CacheEvent::Hit
    );

    cache.reset();
    assert!(cache.is_empty());
    assert_eq!(cache.stats().steps, 0);
    assert_eq!(get(&mut cache, 4), CacheEvent::Miss);
}

#[test]
fn failed_computation_stores_nothing() {
    let mut cache = GeometryCache::new(2);
    let err = cache.get_or_compute(vec![1], || Err(strata_models::Error::Input("boom".into())));
    assert!(err.is_err());
    assert!(cache.is_empty());
    assert_eq!(cache.stats().writes, 0);
}

/// `--no-cache`: every geometry-active step computes, nothing is kept.
#[test]
fn a_disabled_cache_computes_every_step() {
    let mut c = GeometryCache::disabled();
    assert!(!c.is_enabled());
    let mut computed = 0;
    for _ in 0..3 {
        let (m, ev) = c
            .get_or_compute(vec![7], || {
                computed += 1;
                Ok(memory(1.0))
            })
            .unwrap();
        assert_eq!(ev, CacheEvent::Miss);
        assert_eq!(m.dims(), memory(1.0).dims());
    }
    assert_eq!(computed, 3);
    assert!(c.is_empty());
    let st = c.stats();
    assert_eq!(
        (st.steps, st.active_steps, st.hits, st.writes),
        (3, 3, 0, 0)
    );
    assert!(
        GeometryCache::new(0).is_enabled(),
        "new(0) stays a one-entry cache"
    );
}

/// With a Hamming radius r a key hits when every view is within r bits of a stored one; the
/// closest entry wins; a hit keeps the stored key, so a slow drift misses once it is more than r
/// bits from the frames the memory came from.
#[test]
fn near_keys_hit_within_the_hamming_radius_without_drifting() {
    let mut cache = GeometryCache::new(4).with_hamming_radius(2);
    let mut look = |key: Vec<u64>, tag: f32| {
        let (m, ev) = cache.get_or_compute(key, || Ok(memory(tag))).unwrap();
        (m.flatten_all().unwrap().to_vec1::<f32>().unwrap()[0], ev)
    };
    let a = 0b1010_1010u64;
    let b = 0xFFFF_0000u64; // 24 bits from a
    assert_eq!(look(vec![a, b], 1.0), (1.0, CacheEvent::Miss));
    assert_eq!(look(vec![b, a], 2.0), (2.0, CacheEvent::Miss));
    // Two bits off in one view, one in the other: within radius 2 per view.
    assert_eq!(look(vec![a ^ 0b11, b ^ 0b1], 9.0), (1.0, CacheEvent::Hit));
    // Three bits off in one view: a miss, even though the other view is exact.
    assert_eq!(look(vec![a ^ 0b111, b], 3.0), (3.0, CacheEvent::Miss));
    // Closest wins: one bit from entry 3 (a^0b111), two from entry 1 (a).
    assert_eq!(look(vec![a ^ 0b110, b], 9.0), (3.0, CacheEvent::Hit));
    // No drift: the first entry's key is still `a`, so 3 bits away from it misses although
    // the previous hit query was 1 bit from it.
    let mut exact = GeometryCache::new(4).with_hamming_radius(1);
    let mut step = |key: u64, tag: f32| {
        exact
            .get_or_compute(vec![key], || Ok(memory(tag)))
            .unwrap()
            .1
    };
    assert_eq!(step(0, 1.0), CacheEvent::Miss);
    assert_eq!(step(0b1, 1.0), CacheEvent::Hit);
    assert_eq!(step(0b11, 1.0), CacheEvent::Miss);
}

#[test]
fn cache_key_configs_are_checked() {
    let ok = CacheKeyConfig {
        views: Some(vec![1]),
        hamming_radius: 4,
    };
    ok.validate().unwrap();
    assert_eq!(ok.key_views(2).unwrap(), [1]);
    assert_eq!(CacheKeyConfig::default().key_views(3).unwrap(), [0, 1, 2]);
    let err = ok.key_views(1).unwrap_err().to_string();
    assert!(
        err.contains("position 1 does not exist (1 geometry views)"),
        "{err}"
    );
    let wide = CacheKeyConfig {
        views: None,
        hamming_radius: 65,
    };
    assert!(wide.validate().unwrap_err().to_string().contains("64 bits"));
    let empty = CacheKeyConfig {
        views: Some(vec![]),
        hamming_radius: 0,
    };
    assert!(empty.validate().unwrap_err().to_string().contains("empty"));
    // Old strata_config.json files have no cache_key: the default (all views, exact).
    let parsed: CacheKeyConfig = serde_json::from_str("{}").unwrap();
    assert_eq!(parsed, CacheKeyConfig::default());
}
