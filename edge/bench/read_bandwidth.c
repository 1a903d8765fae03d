/* Benchmark: single-core read bandwidth for a buffer of N MiB, the floor under any inference
 * that has to read that many bytes of weights per tick (the `paper` preset: 15.5 M float32
 * parameters = 62 MB, far beyond the 2 MiB of L2 per core here). 31 passes, AVX2 loads into
 * four accumulators, median and best.
 * gcc -O2 -mavx2 -o /tmp/read_bandwidth edge/bench/read_bandwidth.c && taskset -c 0 /tmp/read_bandwidth 62 */
#include <immintrin.h>
#include <stdio.h>
#include <stdlib.h>
#include <time.h>
static double now(){struct timespec t;clock_gettime(CLOCK_MONOTONIC,&t);return t.tv_sec+t.tv_nsec*1e-9;}
int cmp(const void*a,const void*b){double x=*(double*)a,y=*(double*)b;return x<y?-1:x>y;}
int main(int argc,char**argv){
  size_t mb=atoi(argv[1]); size_t n=mb*1024*1024/4; float*a=aligned_alloc(64,n*4);
  for(size_t i=0;i<n;i++)a[i]=i*1e-9f;
  double ts[31]; __m256 s=_mm256_setzero_ps(),s2=s,s3=s,s4=s;
  for(int r=0;r<31;r++){double t=now();
    for(size_t i=0;i<n;i+=32){s=_mm256_add_ps(s,_mm256_load_ps(a+i));s2=_mm256_add_ps(s2,_mm256_load_ps(a+i+8));s3=_mm256_add_ps(s3,_mm256_load_ps(a+i+16));s4=_mm256_add_ps(s4,_mm256_load_ps(a+i+24));}
    ts[r]=now()-t;}
  qsort(ts,31,sizeof(double),cmp); float o[8];_mm256_storeu_ps(o,_mm256_add_ps(_mm256_add_ps(s,s2),_mm256_add_ps(s3,s4)));
  printf("%zu MiB: median %.2f ms = %.1f GB/s, best %.1f GB/s (%g)\n",mb,ts[15]*1e3,mb*1.048576e-3/ts[15],mb*1.048576e-3/ts[0],o[0]);
}
