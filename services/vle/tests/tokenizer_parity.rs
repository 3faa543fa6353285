//! roved's CLIP tokenizer against the reference (OpenAI CLIP's tokenizer as
//! open_clip ships it): ids of `fixtures/tokenizer.json`, made by
//! `fixtures/make_tokenizer_fixture.py`.

use roved_vle::{ClipTokenizer, CONTEXT_LENGTH};

#[test]
fn token_ids_match_the_reference_tokenizer() {
    let fixture: serde_json::Value = serde_json::from_str(include_str!("../fixtures/tokenizer.json")).expect("fixture is JSON");
    let tok = ClipTokenizer::bundled().unwrap();
    assert_eq!(tok.vocab_size() as u64, fixture["vocab_size"].as_u64().unwrap());
    assert_eq!(tok.start as u64, fixture["sot"].as_u64().unwrap());
    assert_eq!(tok.end as u64, fixture["eot"].as_u64().unwrap());
    let cases = fixture["cases"].as_array().unwrap();
    assert!(cases.len() >= 15);
    for case in cases {
        let text = case["text"].as_str().unwrap();
        let ids = |k: &str| case[k].as_array().unwrap().iter().map(|v| v.as_u64().unwrap() as u32).collect::<Vec<_>>();
        assert_eq!(tok.encode(text), ids("encode"), "encode({text:?})");
        let want = ids("ids");
        assert_eq!(want.len(), CONTEXT_LENGTH);
        assert_eq!(tok.tokenize(text).to_vec(), want, "tokenize({text:?})");
    }
}
