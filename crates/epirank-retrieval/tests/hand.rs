//! Hand-computed cases: ties, a query without positives, partial rankings,
//! the reranked merge, category restriction, overlap bins, errors.

use epirank_retrieval::*;

const EPS: f64 = 1e-12;

/// Six 1-D descriptors (similarity = product, exact in f32) and labels.
///
/// ```text
/// item   0  1  2   3    4  5
/// x      1  1  1  -1  0.5  1
/// label  0  1  0   0    2  1
/// ```
///
/// Rankings (equal score → lower index first), positives in brackets:
///
/// - q0: scores j1 1, j2 1, j3 −1, j4 .5, j5 1 → [1, (2), 5, 4, (3)]:
///   ranks 2, 5 → AP = (1/2 + 2/5)/2 = 0.45
/// - q1: [0, 2, (5), 4, 3]: rank 3 → AP = 1/3
/// - q2: [(0), 1, 5, 4, (3)]: ranks 1, 5 → AP = (1 + 2/5)/2 = 0.7
/// - q3 (x = −1, scores reversed): j4 −.5 first, then the −1 ties in index
///   order → [4, (0), 1, (2), 5]: ranks 2, 4 → AP = (1/2 + 2/4)/2 = 0.5
/// - q4: label 2 is unique → no positive → excluded
/// - q5: [0, (1), 2, 4, 3]: rank 2 → AP = 1/2
///
/// mAP = (0.45 + 1/3 + 0.7 + 0.5 + 0.5) / 5; R@1 = 1/5 (q2 only),
/// R@2 = 4/5 (q1 misses), R@3 = 5/5.
const X: [f32; 6] = [1.0, 1.0, 1.0, -1.0, 0.5, 1.0];
const LABELS: [u32; 6] = [0, 1, 0, 0, 2, 1];

fn expected_map() -> f64 {
    (0.45 + 1.0 / 3.0 + 0.7 + 0.5 + 0.5) / 5.0
}

#[test]
fn six_items_with_ties() {
    let ranks = descriptor_ranks(&X, 1, &LABELS, None).unwrap();
    let got: Vec<Vec<u32>> = ranks.iter().map(|r| r.positive_ranks.clone()).collect();
    assert_eq!(
        got,
        vec![vec![2, 5], vec![3], vec![1, 5], vec![2, 4], vec![], vec![2]]
    );
    assert!(ranks.iter().all(|r| r.gallery_size == 5));
    assert!((average_precision(&ranks[0]) - 0.45).abs() < EPS);

    let m = evaluate_descriptors(&X, 1, &LABELS, &[1, 2, 3]).unwrap();
    assert_eq!((m.n_queries, m.n_excluded, m.n_positives), (5, 1, 8));
    assert!((m.map - expected_map()).abs() < EPS);
    assert!((m.recall_at(1).unwrap() - 0.2).abs() < EPS);
    assert!((m.recall_at(2).unwrap() - 0.8).abs() < EPS);
    assert!((m.recall_at(3).unwrap() - 1.0).abs() < EPS);
    assert_eq!(m.recall_at(4), None);
}

#[test]
fn rank_by_scores_breaks_ties_by_index() {
    let scores = [1.0, 1.0, 1.0, -1.0, 0.5, 1.0];
    assert_eq!(
        rank_by_scores(&scores, Some(0)).unwrap(),
        vec![1, 2, 5, 4, 3]
    );
    assert_eq!(
        rank_by_scores(&scores, None).unwrap(),
        vec![0, 1, 2, 5, 4, 3]
    );
    assert!(rank_by_scores(&[0.0, f32::NAN], None).is_err());
}

#[test]
fn full_rankings_match_descriptors() {
    let rankings: Vec<Vec<u32>> = (0..6)
        .map(|q| {
            let scores: Vec<f32> = X.iter().map(|&x| x * X[q]).collect();
            rank_by_scores(&scores, Some(q as u32)).unwrap()
        })
        .collect();
    assert_eq!(rankings[3], vec![4, 0, 1, 2, 5]);
    assert_eq!(
        ranking_ranks(&rankings, &LABELS, None).unwrap(),
        descriptor_ranks(&X, 1, &LABELS, None).unwrap()
    );
    let m = evaluate_rankings(&rankings, &LABELS, &DEFAULT_KS).unwrap();
    assert!((m.map - expected_map()).abs() < EPS);
}

#[test]
fn partial_rankings() {
    // q0 lists [3, 0, 4]: itself (0) is ignored, so 3 is rank 1 and 4 rank 2;
    // the missing items 1, 2, 5 follow in index order (ranks 3, 4, 5), so
    // positive 2 has rank 4: AP = (1/1 + 2/4)/2 = 0.75.
    // q1 lists nothing: index order 0, 2, 3, 4, 5 → positive 5 at rank 5.
    // q2 lists [3, 1]: 3 rank 1; missing 0, 4, 5 → positive 0 at rank 3.
    let rankings: Vec<Vec<u32>> = vec![vec![3, 0, 4], vec![], vec![3, 1], vec![], vec![], vec![1]];
    let ranks = ranking_ranks(&rankings, &LABELS, None).unwrap();
    assert_eq!(ranks[0].positive_ranks, vec![1, 4]);
    assert_eq!(ranks[1].positive_ranks, vec![5]);
    assert_eq!(ranks[2].positive_ranks, vec![1, 3]);
    assert_eq!(ranks[3].positive_ranks, vec![1, 3]); // [0, 1, 2, 4, 5]
    assert_eq!(ranks[5].positive_ranks, vec![1]);
    assert!((average_precision(&ranks[0]) - 0.75).abs() < EPS);
}

#[test]
fn ranking_errors() {
    let bad_index: Vec<Vec<u32>> = vec![vec![6], vec![], vec![], vec![], vec![], vec![]];
    assert!(matches!(
        ranking_ranks(&bad_index, &LABELS, None),
        Err(RetrievalError::IndexOutOfRange {
            query: 0,
            index: 6,
            gallery_size: 6
        })
    ));
    let dup: Vec<Vec<u32>> = vec![vec![], vec![2, 2], vec![], vec![], vec![], vec![]];
    assert!(matches!(
        ranking_ranks(&dup, &LABELS, None),
        Err(RetrievalError::DuplicateIndex { query: 1, index: 2 })
    ));
    let short: Vec<Vec<u32>> = vec![vec![]; 5];
    assert!(matches!(
        ranking_ranks(&short, &LABELS, None),
        Err(RetrievalError::LengthMismatch { .. })
    ));
}

#[test]
fn merge_reranked_top_k() {
    let global = [4, 2, 0, 3, 1];
    assert_eq!(
        merge_reranked(&global, &[0, 2]).unwrap(),
        vec![0, 2, 4, 3, 1]
    );
    assert_eq!(merge_reranked(&global, &[]).unwrap(), global.to_vec());
    // New scores: 0 first; 2 and 3 tie at 0.5 and keep their global order.
    let scored = [(2, 0.5), (0, 0.9), (3, 0.5)];
    assert_eq!(
        merge_reranked_scored(&global, &scored).unwrap(),
        vec![0, 2, 3, 4, 1]
    );
    assert_eq!(
        merge_reranked(&global, &[7]),
        Err(RetrievalError::RerankedNotInGlobal { index: 7 })
    );
    assert_eq!(
        merge_reranked(&global, &[2, 2]),
        Err(RetrievalError::DuplicateReranked { index: 2 })
    );
    assert!(merge_reranked_scored(&global, &[(2, f32::NAN)]).is_err());
}

#[test]
fn same_category_restriction() {
    // Categories: items 3, 4 are category 1, the rest category 0.
    // q0 (cat 0) sees {1, 2, 5} → [1, (2), 5]: rank 2 (item 3 is in another
    //   category, so it is not in q0's gallery) → AP 1/2.
    // q1 sees {0, 2, 5} → [0, 2, (5)] → AP 1/3.  q2 sees {0, 1, 5} → rank 1.
    // q3 (cat 1) sees {4} only: no positive → excluded. q4 sees {3}: excluded.
    // q5 sees {0, 1, 2} → [0, (1), 2] → AP 1/2.
    let cats = [0, 0, 0, 1, 1, 0];
    let ranks = descriptor_ranks(&X, 1, &LABELS, Some(&cats)).unwrap();
    let got: Vec<Vec<u32>> = ranks.iter().map(|r| r.positive_ranks.clone()).collect();
    assert_eq!(
        got,
        vec![vec![2], vec![3], vec![1], vec![], vec![], vec![2]]
    );
    assert_eq!(ranks[3].gallery_size, 1);
    assert_eq!(ranks[0].gallery_size, 3);
    let m = same_category_metrics(&X, 1, &LABELS, &cats, &[1]).unwrap();
    assert_eq!((m.n_queries, m.n_excluded), (4, 2));
    assert!((m.map - (0.5 + 1.0 / 3.0 + 1.0 + 0.5) / 4.0).abs() < EPS);
    // The explicit-ranking path applies the same restriction.
    let rankings: Vec<Vec<u32>> = vec![vec![]; 6];
    let r2 = ranking_ranks(&rankings, &LABELS, Some(&cats)).unwrap();
    // Index order within the category: q0 → [1, (2), 5]; q5 → [0, (1), 2].
    assert_eq!(r2[0].positive_ranks, vec![2]);
    assert_eq!(r2[5].positive_ranks, vec![2]);
}

#[test]
fn per_category_table() {
    let ranks = descriptor_ranks(&X, 1, &LABELS, None).unwrap();
    let cats = [0, 0, 0, 1, 1, 0];
    let table = per_category(&ranks, &cats, &[1]).unwrap();
    assert_eq!(table.len(), 2);
    let c0 = table[0].metrics.as_ref().unwrap();
    assert_eq!(
        (table[0].category, table[0].n_total, c0.n_queries),
        (0, 4, 4)
    );
    assert!((c0.map - (0.45 + 1.0 / 3.0 + 0.7 + 0.5) / 4.0).abs() < EPS);
    let c1 = table[1].metrics.as_ref().unwrap();
    assert_eq!((c1.n_queries, c1.n_excluded), (1, 1));
    assert!((c1.map - 0.5).abs() < EPS);
    // A category whose queries all lack positives has no metrics.
    let t2 = per_category(&ranks, &[0, 0, 0, 0, 9, 0], &[1]).unwrap();
    assert_eq!(t2[1].metrics, None);
}

#[test]
fn pr_curve_points() {
    let r = QueryRanks {
        query: 0,
        gallery_size: 10,
        positive_ranks: vec![2, 5],
    };
    let pts = pr_curve(&r);
    assert_eq!(
        pts,
        vec![
            PrPoint {
                recall: 0.5,
                precision: 0.5
            },
            PrPoint {
                recall: 1.0,
                precision: 0.4
            }
        ]
    );
    let mean = pts.iter().map(|p| p.precision).sum::<f64>() / pts.len() as f64;
    assert!((mean - average_precision(&r)).abs() < EPS);
}

#[test]
fn overlap_bins() {
    let bins = OverlapBins::default();
    assert_eq!(bins.edges().len(), DEFAULT_OVERLAP_BINS + 1);
    assert_eq!(bins.edges()[0], DEFAULT_OVERLAP_MIN);
    assert_eq!(bins.edges()[DEFAULT_OVERLAP_BINS], DEFAULT_OVERLAP_MAX);
    let q = |r: Vec<u32>| QueryRanks {
        query: 0,
        gallery_size: 9,
        positive_ranks: r,
    };
    let ranks = vec![
        q(vec![1]),
        q(vec![2]),
        q(vec![1]),
        q(vec![1, 3]),
        q(vec![4]),
        q(vec![]),
        q(vec![1]),
    ];
    let scores = [0.21, 0.25, 0.79, 0.8, 0.1, 0.5, 0.95];
    let out = r_at_1_by_overlap(&ranks, &scores, &bins).unwrap();
    assert_eq!(out.bins[0].n_queries, 2); // 0.21, 0.25
    assert_eq!(out.bins[0].r_at_1, Some(0.5));
    assert_eq!(out.bins[9].n_queries, 2); // 0.79 and the closed upper edge 0.8
    assert_eq!(out.bins[9].r_at_1, Some(1.0));
    assert_eq!(out.bins[5].r_at_1, None); // only the excluded query
    assert_eq!((out.below.n_queries, out.below.r_at_1), (1, Some(0.0)));
    assert_eq!((out.above.n_queries, out.above.r_at_1), (1, Some(1.0)));
    assert_eq!(out.n_excluded, 1);
    assert!(OverlapBins::new(vec![0.5, 0.5]).is_err());
    assert!(OverlapBins::uniform(0.0, 1.0, 0).is_err());
    assert!(r_at_1_by_overlap(&ranks, &scores[..3], &bins).is_err());
}

#[test]
fn input_errors() {
    assert_eq!(
        evaluate_descriptors(&X, 0, &LABELS, &[1]),
        Err(RetrievalError::ZeroDim)
    );
    assert!(matches!(
        evaluate_descriptors(&X, 4, &LABELS, &[1]),
        Err(RetrievalError::RaggedDescriptors { .. })
    ));
    assert!(matches!(
        evaluate_descriptors(&X, 1, &LABELS[..5], &[1]),
        Err(RetrievalError::LengthMismatch { .. })
    ));
    assert_eq!(
        evaluate_descriptors(&X, 1, &LABELS, &[1, 0]),
        Err(RetrievalError::ZeroK)
    );
    let mut nan = X;
    nan[2] = f32::NAN;
    assert_eq!(
        evaluate_descriptors(&nan, 1, &LABELS, &[1]),
        Err(RetrievalError::NonFiniteDescriptor {
            what: "descriptors",
            index: 2
        })
    );
    assert_eq!(
        evaluate_descriptors(&X, 1, &[0, 1, 2, 3, 4, 5], &[1]),
        Err(RetrievalError::NoEvaluableQueries { n_excluded: 6 })
    );
    assert!(evaluate_descriptors(&[], 1, &[], &[1]).is_err());
}

#[test]
fn split_gallery() {
    // Queries x = [1, -1] with labels [0, 2]; gallery is the six items.
    // q0: scores = X → [0, 1, 2, 5, 4, 3]; positives 0, 2, 3 → ranks 1, 3, 6.
    // q1: label 2 → positive 4; scores −X → [3, 4, …] → rank 2.
    let ranks = descriptor_ranks_split(&[1.0, -1.0], &X, 1, &[0, 2], &LABELS, None).unwrap();
    assert_eq!(ranks[0].positive_ranks, vec![1, 3, 6]);
    assert_eq!(ranks[1].positive_ranks, vec![2]);
    assert_eq!(ranks[0].gallery_size, 6);
    let m = evaluate_descriptors_split(&[1.0, -1.0], &[0, 2], &X, &LABELS, 1, &[1]).unwrap();
    assert!((m.map - ((1.0 + 2.0 / 3.0 + 3.0 / 6.0) / 3.0 + 0.5) / 2.0).abs() < EPS);
    assert_eq!(m.recall_at(1), Some(0.5));
}

#[test]
fn metrics_serialise() {
    let m = evaluate_descriptors(&X, 1, &LABELS, &DEFAULT_KS).unwrap();
    let json = serde_json::to_string(&m).unwrap();
    assert!(json.contains("\"map\"") && json.contains("\"n_excluded\":1"));
}
