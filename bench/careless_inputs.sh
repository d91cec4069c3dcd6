#!/usr/bin/env bash
# Careless inputs against a checkout of avi-orch: one line per case, "case | exit | stderr lines | last line".
#   bash bench/careless_inputs.sh [CHECKOUT]   (default: this one; another checkout runs with the same venv)
# Good output: every case exits 2 with one stderr line, and "nothing written:" lists nothing.
ROOT=$(cd "$(dirname "$0")/.." && pwd)
CODE=$(cd "${1:-$ROOT}" && pwd)
W=$(mktemp -d); cd "$W" || exit 1
A="env PYTHONPATH=$CODE $ROOT/.venv/bin/python -m avi_orch.cli"
TINY=$ROOT/jobs/four_rooms_tiny.toml
show() { local name="$1"; shift; "$@" 2>"$W/err" >/dev/null; rc=$?; n=$(wc -l < "$W/err")
         echo "$name | $rc | $n | $(grep -v '^$' "$W/err" | tail -1 | cut -c1-150)"; }
sed 's/name = "four-rooms-tiny"/name = "x"/' "$TINY" > ok.toml
printf 'name="x"\n[learner]\nnoise = nan\n' > nan.toml
printf 'name="x"\n[env.layout]\nbase="nine-rooms"\nfinal_room=[5,5]\n[regions]\nkind="full-rooms"\n' > room.toml
printf 'name="x"\n[env]\noption_horizon = 9223372036854775807\n' > hang.toml
printf 'name="x"\n[regions]\nkind="explicit"\n[[regions.list]]\nname="a"\nlow=[0.5,0.5]\nhigh=[1.0,1.0]\n[[regions.list]]\nname="w"\nlow=[8.5,0.5]\nhigh=[9.5,1.5]\n[edges]\nkind="explicit"\nlist=[["a","w"]]\n' > wall.toml
printf 'name = "x"\nseed = 99999999999999999999\n' > bigseed.toml
printf '\xff\xfe name' > utf.toml
python3 -c "print('name=\"x\"\nv=' + '['*3000 + ']'*3000)" > deep.toml
show "NaN noise" $A run nan.toml --store s1
show "final_room outside grid" $A check room.toml
show "option_horizon 2**63" $A check hang.toml
show "region inside a wall" $A check wall.toml
show "seed above 2**63" $A check bigseed.toml
show "non-UTF-8 file" $A check utf.toml
show "3000-deep TOML" $A check deep.toml
show "--seed -1" $A run ok.toml --store s2 --seed -1 --workers 0
show "--name ../../x" $A run ok.toml --store s3 --name ../../x
show "--store is a file" $A runs --store ok.toml
show "--dask local:abc" $A run ok.toml --store s4 --dask local:abc
show "--dask local:0" $A run ok.toml --store s4 --dask local:0
show "--dask unreachable" env DASK_DISTRIBUTED__COMM__TIMEOUTS__CONNECT=2s $A run ok.toml --store s5 --dask tcp://127.0.0.1:9
show "--store zzz://b/x" $A run ok.toml --store zzz://b/x --catalog c1
show "--store s3:// (no bucket)" $A runs --store s3://
mkdir -p bad-exp && echo '{damaged' > bad-exp/meta.json
show "--results-data is a file" $A run ok.toml --store s6 --results-data ok.toml
show "--results-data damaged" $A run ok.toml --store s6 --results-data bad-exp
echo "nothing written: $(ls -d s1 s2/runs/x* s3 s4 s5/runs/x* s6 c1 ../x 2>/dev/null | tr '\n' ' ')"
rm -rf "$W"
