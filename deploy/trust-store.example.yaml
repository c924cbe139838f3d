# A vehicle's trust store: which RSU may sign with which key, when and where (YAML or JSON).
# `v2i keys generate --rsu-id ID --out DIR` makes a key pair and adds its entry to
# DIR/trust-store.yaml (or --trust-store FILE). The private key stays on the RSU; this file holds
# public keys only. A key's id on the wire is the last 8 bytes of the SHA-256 of its DER
# SubjectPublicKeyInfo (shared/wire/signing.py).
rsus:
  rsu0:                      # the RSU id the messages carry
    keys:                    # one or more; a key may sign only for this RSU
      - public_key: |        # PEM SubjectPublicKeyInfo of a P-256 (secp256r1) key
          -----BEGIN PUBLIC KEY-----
          MFkwEwYHKoZIzj0CAQYIKoZIzj0DAQcDQgAEr5wb9kSFj1Hxu4macYZof3jyp7KW
          OpSp6hvtg8WdipdFYEOcaRUW9+v6nKe8wFFdUm5eOsaj/K9NNPiA/vyLpg==
          -----END PUBLIC KEY-----
        not_before: '2026-12-01T00:00:00Z'   # validity period, with a time zone
        not_after: '2027-12-01T00:00:00Z'
        regions: [demo]      # the regions (v2i rsu --region) it may publish in
