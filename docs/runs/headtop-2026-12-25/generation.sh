set -e
cd /work/main
for set in 1234 5151; do for prior in pca mixture; do
  s=$(date +%s)
  gdna eval generation /work/dev/H${set}solid --count 32 --train-data /work/dev/v8data --prior $prior --out /work/dev/gen_top/h${set}-$prior > /work/dev/gen_top/h${set}-$prior.log 2>&1
  echo "h${set}-$prior $(( $(date +%s) - s )) s" >> /work/dev/gen_top/times.txt
done; done
